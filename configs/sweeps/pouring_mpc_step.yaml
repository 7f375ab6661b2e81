# A Ray Tune grid over gradient MPC's step size and horizon on pouring, each trial the paper's 11 targets (about
# 5 minutes in all on 2 cores, two trials at a time). Needs the ray extra (scripts/setup.sh ray).
# python train.py sweep --config configs/sweeps/pouring_mpc_step.yaml --out runs/sweeps/pouring_mpc_step
# Schema: spnets_gym.jobs.sweep.SweepConfig.
base: configs/control/pouring.yaml
command: evaluate
parameters:
  mpc.step_size: {grid: [0.1, 0.25, 0.5]}
  mpc.horizon: {grid: [5, 10]}
overrides:
  policy: mpc
  evaluation.video: false
metric: mean_abs_error_grams
mode: min
