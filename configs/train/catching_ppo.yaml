# Stable-Baselines3 PPO on the catching scene from the 160 × 120 camera labels (SB3's CnnPolicy), 8 copies
# in one batched simulation. A model-free baseline for the APG policy; evaluated as APG is.
# python train.py train ppo --config configs/train/catching_ppo.yaml --out runs/catching_ppo
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: ppo
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  total_timesteps: 200000
  n_steps: 60
  batch_size: 120
  checkpoint_every: 20000
  eval_every: 20000
evaluation:
  sets: [paper, clockwise]
