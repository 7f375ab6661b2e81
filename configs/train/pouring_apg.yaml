# Analytic policy gradients on the pouring scene (beyond the paper, which trains a policy only for catching):
# an MLP on the state vector (the target as a fraction of the liquid, where the liquid is, the cup's angle),
# start states from a pool of the 11 paper targets recorded once under the scripted pourer (steps 0-150, the
# cup's angle perturbed by 0.05 rad), 300 iterations of B = 8, T = 10; evaluated on the 11 targets.
# python train.py train apg --config configs/train/pouring_apg.yaml --out runs/pouring_apg
# Status: one run, the policy does not learn the task (docs/learning.md); kept as the experiment's record.
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: pouring
  preset: configs/scenes/pouring.yaml
  obs_mode: state
algorithm:
  iterations: 300
  checkpoint_every: 50
  eval_every: 50
  eval_steps: 250
  start:
    source: pool
    max_advance: 150
    paper_set: true
    noise: 0.05
