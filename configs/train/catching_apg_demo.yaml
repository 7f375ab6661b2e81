# The README's main job: analytic policy gradients on the catching scene, a few minutes on 2 CPU cores.
# The paper's CNN on the 160 × 120 camera labels (259 particles, the default scene) with LayerNorm on its hidden
# layer, start states from a pool of the scene's 8 CCW paper sequences recorded once under the scripted catcher
# (steps 60-470, target cup's x perturbed by 5 cm), 200 iterations of B = 8, T = 10 at learning rate 1e-3 (the
# paper's 2.5e-5 for 1,200 iterations barely moves the policy: docs/learning.md); evaluated every 50 iterations
# on the two 3.3 s sequences and at the end on the 8 CCW ones. Without the LayerNorm the hidden ReLUs die under
# Adam at 1e-3 and some seeds end with a constant policy (docs/learning.md, "Why seeds failed").
# python train.py train apg --config configs/train/catching_apg_demo.yaml --out runs/catching_apg_demo
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  iterations: 200
  checkpoint_every: 50
  eval_every: 50
  eval_steps: 340
  network:
    layer_norm: true
  start:
    source: pool
    min_advance: 60
    max_advance: 470
    paper_set: true
    noise: 0.05
