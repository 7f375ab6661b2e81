# The plate by a distilled policy fine-tuned with analytic gradients: each seed's policy of
# `configs/train/plate_distill.yaml` (gradient MPC distilled into an MLP, run first with --seeds into
# runs/plate_distill_seeds) is the start of APG through the simulation. Episodes are continued across iterations
# from the level plate to the 150-step time limit (start.source: continue), so the gradient is taken on the
# states the policy itself visits; 10-step windows backpropagated whole, the target bowl sampled, a learning rate
# 10x below APG's default. Evaluated on the 8 bowls.
# Status: measured over seeds 0-4, it makes the distilled policy worse (median 81.7 -> 68.0 %; docs/learning.md).
# python train.py train distill --config configs/train/plate_distill.yaml --seeds 0-4 --out runs/plate_distill_seeds
# python train.py train apg --config configs/train/plate_apg_from_distill.yaml --seeds 0-4 --out runs/plate_apg_from_distill
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
init_from: runs/plate_distill_seeds/seed_{seed}
env:
  scene: plate
  preset: configs/scenes/plate.yaml
  obs_mode: state
algorithm:
  iterations: 150
  learning_rate: 1.0e-4
  checkpoint_every: 50
  eval_every: 50
  eval_steps: 150
  network:
    mlp_hidden: [128, 128]
    normalize_observations: true
  start:
    source: continue
    max_advance: 0
