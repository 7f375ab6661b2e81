# Analytic policy gradients on the plate scene (beyond the paper, which trains a policy only for catching):
# an MLP on the state vector (the target bowl one-hot, where the liquid is, the plate's tilt), start states
# from a pool of the 8 target bowls recorded once under the scripted dip (steps 0-60, the default; the tilt perturbed by
# 0.05 rad), 300 iterations of B = 8, T = 10; evaluated on the 8 bowls.
# python train.py train apg --config configs/train/plate_apg.yaml --out runs/plate_apg
# Status: one run, the policy does not learn the task (docs/learning.md); kept as the experiment's record.
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  obs_mode: state
algorithm:
  iterations: 300
  checkpoint_every: 50
  eval_every: 50
  eval_steps: 150
  start:
    source: pool
    paper_set: true
    noise: 0.05
