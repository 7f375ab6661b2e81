# SHAC-style actor-critic on the plate scene (beyond the paper): analytic gradients through 16-step windows
# plus a learned value for what lies beyond them (policies/critic.py), episodes continued across iterations
# from the level plate (start.source: continue) to the 150-step time limit, Gaussian action noise for
# exploration, the target bowl sampled; evaluated on the 8 bowls.
# python train.py train apg --config configs/train/plate_apg_shac.yaml --out runs/plate_shac
# Status: one run, not learned: 7.4 % in the target bowl (docs/learning.md).
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  obs_mode: state
algorithm:
  iterations: 600
  horizon: 16
  discount: 0.99
  action_noise: 0.2
  observation_gradient: false
  checkpoint_every: 50
  eval_every: 100
  eval_steps: 150
  network:
    normalize_observations: true
  critic:
    learning_rate: 2.0e-3
  start:
    source: continue
    max_advance: 0
