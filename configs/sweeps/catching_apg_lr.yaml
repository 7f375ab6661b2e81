# A Ray Tune search over APG's learning rate and horizon on the quick catching config (a minute or two a trial on
# 2 cores), ASHA stopping the trials that lag after two evaluations. Needs the ray extra (scripts/setup.sh ray).
# python train.py sweep --config configs/sweeps/catching_apg_lr.yaml --out runs/sweeps/catching_apg_lr
# Schema: spnets_gym.jobs.sweep.SweepConfig.
base: configs/train/catching_apg_quick.yaml
command: train
parameters:
  algorithm.learning_rate: {loguniform: [1.0e-4, 1.0e-2]}
  algorithm.horizon: {choice: [5, 10]}
overrides:
  algorithm.eval_every: 5
  evaluation.video: false
metric: mean_return
mode: max
samples: 6
scheduler: asha
grace_period: 2
