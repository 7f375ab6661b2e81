# SHAC-style actor-critic on the catching scene (beyond the paper): the paper's CNN on the camera labels,
# analytic gradients through 16-step windows plus a learned value (on the state vector's controlled and task
# blocks, not the particle statistics) for what lies beyond them, the 8 CCW paper sequences' episodes
# continued from their start to the 480-step time limit (start.source: continue): no MPC or scripted data,
# no sampled mid-episode starts. Evaluated on the 8 CCW and the 8 CW sequences.
# python train.py train apg --config configs/train/catching_apg_shac.yaml --out runs/catching_shac
# Status: two runs (lr 1e-3, 2e-4), the CNN saturated by iteration 29 / 34 and stopped learning (docs/learning.md).
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  iterations: 300
  horizon: 16
  discount: 0.99
  action_noise: 0.2
  checkpoint_every: 50
  eval_every: 100
  eval_steps: 340
  critic:
    learning_rate: 2.0e-3
    features: [time, controlled, control, object_positions, source_schedule, switch_time, liquid_fractions]
  start:
    source: continue
    max_advance: 0
    paper_set: true
evaluation:
  sets: [paper, clockwise]
