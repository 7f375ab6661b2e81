# The SPlisHSPlasH study on the ladle's own sequences (paper §5.1's scene): the scripted scoop and pour fitted,
# another ladle motion held out (spnets_gym.identify_external.HELD_OUT_SCRIPT).
# python train.py identify-external --config configs/identify/splishsplash_ladle.yaml --out runs/identify_external_ladle
# Only what differs from configs/identify/splishsplash.yaml (the code defaults, a dam break): the liquid fills the
# tank 8 cm deep, the ladle follows the scene's default script (copied here: the study's default parks it), 620
# frames, and 30 frames of settling before frame 0.
scene:
  fill_length: null
  fill_depth: 0.08
  script:                              # spnets_gym.scenes.ladle.DEFAULT_SCRIPT: [step, x, bottom_y, tilt_deg]
    - [0.0, -0.05, 0.14, 0.0]
    - [40.0, -0.05, 0.14, 0.0]
    - [140.0, -0.05, 0.013, 0.0]
    - [240.0, 0.0, 0.013, 0.0]
    - [340.0, 0.0, 0.14, 0.0]
    - [380.0, 0.0, 0.14, 0.0]
    - [460.0, -0.02, 0.14, 115.0]
    - [540.0, -0.02, 0.14, 115.0]
    - [620.0, -0.05, 0.14, 0.0]
held_out_overrides:
  fill_length: null
  fill_depth: 0.08
  script:                              # spnets_gym.identify_external.HELD_OUT_SCRIPT
    - [0.0, 0.02, 0.14, 0.0]
    - [40.0, 0.02, 0.14, 0.0]
    - [130.0, 0.02, 0.013, 0.0]
    - [220.0, -0.03, 0.013, 0.0]
    - [310.0, -0.03, 0.13, 0.0]
    - [350.0, -0.03, 0.13, 0.0]
    - [410.0, 0.0, 0.13, 125.0]
    - [500.0, 0.0, 0.13, 125.0]
    - [580.0, 0.02, 0.14, 0.0]
solver:
  frames: 620
  settle_frames: 30
viscosities: [0.001, 0.1]
fit_min_speed: 0.01
iterations: 150
held_out:
  iterations: [3]
