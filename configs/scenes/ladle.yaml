# The ladle scene (paper appendix D, Fig. 2): a scripted ladle scoops liquid out of a tank and pours it back.
# This preset is the code defaults of spnets_gym.scenes.ladle.LadleConfig (every field, its unit and meaning:
# `python -c "import spnets_gym.scenes.ladle as m; help(m.LadleConfig)"`).
# Write here only values that differ from the code. Each key, at any depth, is merged over the scene's
# own defaults (a nested section such as `physics:` keeps every key it does not name); unknown keys are
# rejected. Units: metres, seconds, radians, grams. Example:
#   resolution: 0.5                # 2 cm spacing, 1/8 of the particles
