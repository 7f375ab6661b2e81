# Gradient MPC on the catching scene (paper §5.2, appendix D.2): the 8 counter-clockwise sequences, then the
# 8 clockwise ones (generalisation; the paper reports CW only for its learned policy).
# python train.py evaluate --policy mpc --config configs/control/catching.yaml --out runs/control/catching
# Schema: spnets_gym.jobs.evaluate.EvaluateConfig; only values that differ from the code.
env:
  scene: catching
  preset: configs/scenes/catching.yaml
evaluation:
  sets: [paper, clockwise]
