# A reduced APG run on the catching scene that finishes in a few minutes on 2 CPU cores: 27 particles
# (resolution 0.5), a pool of 2 episodes under the scene's scripted catcher, recorded once, from which 20
# iterations of B = 4 start states are drawn while the liquid is falling (steps 100-200), horizon 5;
# a quick evaluation (the two 3.3 s CCW sequences, 30 steps). For trying the pipeline, not for results.
# python train.py train apg --config configs/train/catching_apg_quick.yaml --out runs/catching_apg_quick
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: catching
  preset: configs/scenes/catching.yaml
  overrides: {resolution: 0.5}
algorithm:
  iterations: 20
  batch_size: 4
  horizon: 5
  learning_rate: 1.0e-4
  checkpoint_every: 5
  start:
    source: pool
    min_advance: 100
    max_advance: 200
    pool_episodes: 2
    noise: 0.05
evaluation:
  quick: true
