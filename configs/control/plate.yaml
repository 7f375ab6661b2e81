# Gradient MPC on the plate scene (paper §5.2, appendix D.2): the 8 target bowls.
# python train.py evaluate --policy mpc --config configs/control/plate.yaml --out runs/control/plate
# The step size is twice the planner's default: 0.5 puts 94.4 % (median over jitter seeds 0-2) in the target
# bowl and 4 of 8 bowls at >= 95 %, against 85.4 % and 1 of 8 at 0.25 (configs/sweeps/plate_mpc.yaml and
# docs/control.md, "The plate: step size").
# Schema: spnets_gym.jobs.evaluate.EvaluateConfig; only values that differ from the code.
env:
  scene: plate
  preset: configs/scenes/plate.yaml
mpc:
  step_size: 0.5
