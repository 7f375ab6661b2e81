# Catching that generalises: the main job's learner (APG, the paper's CNN with LayerNorm on its hidden layer)
# trained from a pool of the catching scene's `both_senses` sequences — both rotation senses × both initial
# directions × switch times that are not the paper's (2.8 / 3.9 / 5.0 / 6.1 s) — so the paper's 8 clockwise
# sequences stay unseen; evaluated on the 8 CCW and the 8 CW paper sequences.
# python train.py train apg --config configs/train/catching_apg_general.yaml --seeds 0-4 --out runs/catching_apg_general
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  iterations: 300
  checkpoint_every: 50
  eval_every: 100
  eval_steps: 340
  network:
    layer_norm: true
  start:
    source: pool
    variation_set: both_senses
    min_advance: 60
    max_advance: 470
    noise: 0.05
evaluation:
  sets: [paper, clockwise]
