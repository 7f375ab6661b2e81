# A tiny SPlisHSPlasH identification study for tests and smoke runs: a small ladle sweeping a small tank (fitted)
# and a small dam break (held out); 40 frames at 4 sub-steps.
# Schema: spnets_gym.identify_external.ExternalIdentifyConfig; only values that differ from the code.
# The full resolution's 1 cm spacing is kept: at 2 cm SPlisHSPlasH's volume maps let the liquid through 1-2 cm
# walls. The ladle stays 1.5 cm above the floor: squeezed between the two, SPlisHSPlasH pushes liquid through it.
scene:
  tank_inner_size: [0.10, 0.05, 0.06] # [m]
  fill_length: null                   # the whole floor (the study's default is a dam-break column)
  fill_depth: 0.03                    # [m]
  bowl_radius: 0.015                  # [m] a small ladle for the small tank
  handle_radius: 0.004                # [m]
  handle_length: 0.12                 # [m]
  script:                             # [step, x, bottom_y, tilt_deg]: descend into the liquid, then sweep +x
    - [0.0, -0.025, 0.07, 0.0]
    - [10.0, -0.025, 0.025, 0.0]
    - [40.0, 0.02, 0.025, 0.0]
  episode_steps: 40
held_out_overrides:                   # a small dam break, the ladle parked above it
  fill_length: 0.05
  fill_depth: 0.04
  script: [[0.0, 0.02, 0.07, 0.0]]
solver:
  frames: 40
  settle_frames: 10
  substeps: 4                         # 2 lets the liquid through the floor here
viscosities: [0.005, 0.05]
parameters: [viscosity]
iterations: 5
batch_size: 4
held_out:
  horizon: 5
  iterations: [3]
