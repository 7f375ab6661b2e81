# Gradient MPC on the pouring scene (paper §5.2, appendix D.2): 11 targets from 75 to 275 g.
# python train.py evaluate --policy mpc --config configs/control/pouring.yaml --out runs/control/pouring
# Schema: spnets_gym.jobs.evaluate.EvaluateConfig (env: EnvSpec, mpc: MPCConfig, evaluation: EvaluationConfig);
# only values that differ from the code; unknown keys are rejected.
env:
  scene: pouring
  preset: configs/scenes/pouring.yaml
