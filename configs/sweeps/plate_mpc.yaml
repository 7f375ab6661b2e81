# A Ray Tune grid over gradient MPC's restarts and step size on the plate, each trial the paper's 8 bowls once
# (evaluation seed 0; about 15 minutes on 2 cores, two trials at a time). Needs the ray extra.
# python train.py sweep --config configs/sweeps/plate_mpc.yaml --out runs/sweeps/plate_mpc
# Schema: spnets_gym.jobs.sweep.SweepConfig.
base: configs/control/plate.yaml
command: evaluate
parameters:
  mpc.restarts: {grid: [1, 3]}
  mpc.step_size: {grid: [0.1, 0.25, 0.5]}
overrides:
  policy: mpc
  evaluation.video: false
metric: mean_percent_in_target
mode: max
