# Stable-Baselines3 PPO on the plate scene from the state vector (SB3's MlpPolicy), 8 copies in one batched
# simulation, one 150-step episode per copy per rollout, the target bowl sampled; evaluated on the 8 bowls as the
# distilled policy is (the model-free baseline of docs/learning.md's plate comparison).
# python train.py train ppo --config configs/train/plate_ppo.yaml --out runs/plate_ppo
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: ppo
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  obs_mode: state
algorithm:
  total_timesteps: 1000000
  n_steps: 150
  batch_size: 200
  checkpoint_every: 12000
  eval_every: 12000
  eval_steps: 150
