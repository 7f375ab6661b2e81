# Gradient MPC on the plate scene (paper §5.2, appendix D.2): the 8 target bowls.
# python train.py evaluate --policy mpc --config configs/control/plate.yaml --out runs/control/plate
# The step size is twice the planner's default: 0.5 puts 94.4 % (median over jitter seeds 0-2) in the target
# bowl and 4 of 8 bowls at >= 95 %, against 85.4 % and 1 of 8 at 0.25 (configs/sweeps/plate_mpc.yaml and
# docs/control.md, "The plate: step size"). The loss's target point lies 0.40 m from the plate's centre towards
# the target bowl, beyond the bowl's centre at 0.22 m (the paper's "a point in the direction of the target
# bowl"): 98.0 % (median over seeds 0-2) and 8, 6, 6 of 8 bowls at >= 95 % (docs/control.md, "The plate: a
# target point beyond the bowl"). The evaluation's return is this loss too; the % in the bowl does not depend on it.
# Schema: spnets_gym.jobs.evaluate.EvaluateConfig; only values that differ from the code.
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  overrides:
    loss_reach: 0.40
mpc:
  step_size: 0.5
