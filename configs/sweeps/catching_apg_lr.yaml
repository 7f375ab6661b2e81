# A Ray Tune search over the main job's learning rate and horizon (APG on catching, the CNN with LayerNorm), each
# trial 60 iterations with an evaluation on the two 3.3 s sequences every 20 and ASHA stopping the trials that lag
# after two of them; the final evaluation is the quick set (a few minutes in all on 2 cores, two trials at a time).
# Needs the ray extra (scripts/setup.sh ray).
# python train.py sweep --config configs/sweeps/catching_apg_lr.yaml --out runs/sweeps/catching_apg_lr
# Schema: spnets_gym.jobs.sweep.SweepConfig.
base: configs/train/catching_apg_demo.yaml
command: train
parameters:
  algorithm.learning_rate: {loguniform: [3.0e-4, 3.0e-3]}
  algorithm.horizon: {choice: [5, 10]}
overrides:
  algorithm.iterations: 60
  algorithm.eval_every: 20
  algorithm.checkpoint_every: 20
  evaluation.quick: true
  evaluation.quick_steps: 340
  evaluation.video: false
metric: mean_percent_caught
mode: max
samples: 6
scheduler: asha
grace_period: 2
