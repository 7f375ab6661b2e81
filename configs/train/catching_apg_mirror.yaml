# Catching that generalises to the clockwise sequences it never sees: the main job (APG, the paper's CNN with
# LayerNorm, trained on the 8 CCW sequences) with a CNN equivariant to the scene's left-right mirror
# (`network.mirror_signs: [-1]`: flipping the image negates the cup's velocity). The CW sequences are the mirror
# images of the CCW ones, so what the policy learns on CCW it does on CW mirrored. Evaluated on both sets.
# The start states' target cup is perturbed by 15 cm (the demo's 5 cm never shows the policy a stream far from
# its cup: with it, the policy learned to follow the source cup and missed every stream that leads it;
# docs/learning.md, "Catching the clockwise sequences it never saw").
# python train.py train apg --config configs/train/catching_apg_mirror.yaml --seeds 0-4 --out runs/catching_apg_mirror
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: catching
  preset: configs/scenes/catching.yaml
algorithm:
  iterations: 150
  checkpoint_every: 50
  eval_every: 50
  eval_steps: 340
  network:
    layer_norm: true
    mirror_signs: [-1]
  start:
    source: pool
    min_advance: 60
    max_advance: 470
    paper_set: true
    noise: 0.15
evaluation:
  sets: [paper, clockwise]
