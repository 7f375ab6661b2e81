# Stable-Baselines3 SAC on the catching scene from the 160 × 120 camera labels (SB3's CnnPolicy), 4 copies
# in one batched simulation, a 20,000-transition replay buffer (images are 19 kB each).
# python train.py train sac --config configs/train/catching_sac.yaml --out runs/catching_sac
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: sac
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  learning_starts: 1000
  checkpoint_every: 20000
  eval_every: 20000
evaluation:
  sets: [paper, clockwise]
