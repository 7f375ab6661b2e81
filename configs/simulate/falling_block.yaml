# The quick-start job: 2,744 particles (14³, 5 cm apart, 343 kg of water) fall 0.45 m into a 1.5 × 1.5 × 0.8 m box.
# This preset is the code defaults of spnets_gym.jobs.simulate.FallingBlockConfig (`help()` lists every field with
# its unit). Write here only values that differ from the code; sections merge key by key over the defaults and
# unknown keys are rejected. Units: metres, seconds. Example:
#   steps: 120            # 2 s at 60 steps per second
#   physics: {iterations: 6}
