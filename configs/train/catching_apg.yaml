# Analytic policy gradients on the catching scene with the paper's settings (§5.3, appendix D.3): the CNN
# policy on the 160 × 120 camera labels, Adam with learning rate 2.5e-5 for 1,200 iterations, B = 8 start
# states per iteration taken from the recorded gradient-MPC episodes of the 8 counter-clockwise paper
# sequences (paper_set) at random steps, with the target cup's x perturbed by Gaussian noise; evaluated on
# the 8 CCW sequences and the 8 CW ones (generalisation).
# python train.py train apg --config configs/train/catching_apg.yaml --out runs/catching_apg
# Cost on 2 CPU cores (shared): ~15 min to record the 8 MPC episodes, then ~1-1.5 s per iteration.
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  iterations: 1200
  learning_rate: 2.5e-5
  checkpoint_every: 50
  start:
    source: pool
    behaviour: mpc
    max_advance: 470
    paper_set: true
    noise: 0.05          # [m] std of the target cup's x perturbation (the paper does not give it)
evaluation:
  sets: [paper, clockwise]
