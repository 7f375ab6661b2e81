# Pouring by a policy network: gradient MPC (the default MPCConfig, as `train.py evaluate --policy mpc --config
# configs/control/pouring.yaml`) distilled by DAgger into an MLP on the state vector. 4 rounds of 16 episodes with
# targets sampled uniformly in 75-275 g by the scene (not the paper's 11); round 0 the expert drives, round r
# executes its action with probability 0.5^r, the student's otherwise; after each round the MLP is refitted
# to every (state vector, MPC action) pair so far. Evaluated on the paper's 11 targets.
# python train.py train distill --config configs/train/pouring_distill.yaml --seeds 0-4 --out runs/pouring_distill
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: distill
env:
  scene: pouring
  preset: configs/scenes/pouring.yaml
  obs_mode: state
algorithm:
  network:
    mlp_hidden: [128, 128]
    normalize_observations: true
