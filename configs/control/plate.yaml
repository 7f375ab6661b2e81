# Gradient MPC on the plate scene (paper §5.2, appendix D.2): the 8 target bowls.
# python train.py evaluate --policy mpc --config configs/control/plate.yaml --out runs/control/plate
# Schema: spnets_gym.jobs.evaluate.EvaluateConfig; only values that differ from the code.
env:
  scene: plate
  preset: configs/scenes/plate.yaml
