# Stable-Baselines3 SAC on the plate scene from the state vector (SB3's MlpPolicy), 4 copies in one batched
# simulation, the target bowl sampled; evaluated on the 8 bowls (the plate comparison of docs/learning.md).
# python train.py train sac --config configs/train/plate_sac.yaml --out runs/plate_sac
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: sac
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  obs_mode: state
algorithm:
  total_timesteps: 1000000
  buffer_size: 200000
  learning_starts: 600
  checkpoint_every: 6000
  eval_every: 6000
  eval_steps: 150
