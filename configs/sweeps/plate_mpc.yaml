# A Ray Tune grid over gradient MPC's step size and horizon on the plate, each setting on the paper's 8 bowls at
# three start-jitter seeds (evaluation.seed is a parameter: the table's rows are single runs, group them by
# setting). About 5 minutes on 2 cores, two trials at a time, without videos. Needs the ray extra.
# python train.py sweep --config configs/sweeps/plate_mpc.yaml --out runs/sweeps/plate_mpc
# Schema: spnets_gym.jobs.sweep.SweepConfig.
base: configs/control/plate.yaml
command: evaluate
parameters:
  mpc.step_size: {grid: [0.25, 0.5, 0.75]}
  mpc.horizon: {grid: [10, 12]}
  evaluation.seed: {grid: [0, 1, 2]}
overrides:
  policy: mpc
  evaluation.video: false
  env.overrides.loss_reach: null  # the scene's default target point, as docs/control.md's step-size table had it
metric: mean_percent_in_target
mode: max
