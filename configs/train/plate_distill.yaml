# The plate by a policy network: gradient MPC (as `train.py evaluate --policy mpc --config
# configs/control/plate.yaml`: step size 0.5) distilled by DAgger into an MLP on the state vector. 4 rounds of 16 episodes with
# target bowls sampled by the scene (the plate has only its 8 bowls; the liquid's start jitter differs from the
# evaluation's); round 0 the expert drives, round r executes its action with probability 0.5^r, the student's
# otherwise; after each round the MLP is refitted to every (state vector, MPC action) pair so far. Evaluated on
# the 8 bowls.
# python train.py train distill --config configs/train/plate_distill.yaml --seeds 0-4 --out runs/plate_distill
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: distill
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  obs_mode: state
algorithm:
  network:
    mlp_hidden: [128, 128]
    normalize_observations: true
  expert:
    step_size: 0.5
