# A tiny identification study for tests and smoke runs (64 particles, 40 frames, ~5 s per run).
# Schema: spnets_gym.identify.IdentifyConfig; only values that differ from the code; unknown keys are rejected.
scene:
  resolution: 0.5                     # 2 cm spacing
  tank_inner_size: [0.16, 0.06, 0.08] # [m]
  fill_depth: 0.04                    # [m]
  script:                             # [step, x, bottom_y, tilt_deg]: descend into the liquid, then sweep
    - [0.0, -0.03, 0.07, 0.0]
    - [10.0, -0.03, 0.012, 0.0]
    - [40.0, 0.03, 0.012, 0.0]
  episode_steps: 40
truth:
  frames: 40
  substeps: 1            # the model's Δt and passes in float64 (the model runs float32): only rounding differs
parameters: [viscosity]
truths: [[60.0]]
initial_factor: [0.7]
iterations: 30
batch_size: 4
learning_rate: 0.03
