# SHAC-style actor-critic on the pouring scene (beyond the paper): analytic gradients through 16-step windows
# plus a learned value for what lies beyond them (policies/critic.py: TD(λ) targets, a target critic,
# standardised inputs), episodes continued across iterations to the 360-step time limit (start.source:
# continue) so that training needs neither MPC data nor short episodes; a new episode starts 0-120 steps
# into a scripted pour (data for the critic on what pouring leads to), and Gaussian action noise explores.
# The reward is the paper's loss re-weighted for a value learner (docs/learning.md): the turn-back term
# θ² at 0.05 instead of 1 (at 1, a pour and its turn back cost more than never pouring, ~20 against ~9.5
# discounted), plus the task's overshoot cost (overshoot_weight; the paper's loss does not see an
# overshoot). Targets sampled in [75, 275] g; evaluated on the 11 paper targets.
# python train.py train apg --config configs/train/pouring_apg_shac.yaml --out runs/pouring_shac
# Status: one run, not learned: it pours more for larger targets, far too little (docs/learning.md).
# Schema: spnets_gym.jobs.train.TrainConfig; only values that differ from the code.
trainer: apg
env:
  scene: pouring
  preset: configs/scenes/pouring.yaml
  obs_mode: state
  overrides:
    overshoot_weight: 2.0
    rotation_weight: 0.05
algorithm:
  iterations: 500
  horizon: 16
  discount: 0.99
  action_noise: 0.2
  observation_gradient: false
  checkpoint_every: 50
  eval_every: 50
  eval_steps: 360
  network:
    normalize_observations: true
  critic:
    learning_rate: 2.0e-3
    # not the particle statistics: through them the value's input gradient swamps the actor's (docs/learning.md)
    features: [time, controlled, control, target_fraction, liquid_fractions]
  start:
    source: continue
    max_advance: 120
