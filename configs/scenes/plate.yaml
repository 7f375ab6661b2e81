# The plate scene (paper appendix D.2): tilt a plate so its liquid lands in the target bowl (1 of 8).
# This preset is the code defaults of spnets_gym.scenes.plate.PlateConfig (every field, its unit and meaning:
# `python -c "import spnets_gym.scenes.plate as m; help(m.PlateConfig)"`).
# Write here only values that differ from the code. Each key, at any depth, is merged over the scene's
# own defaults (a nested section such as `physics:` keeps every key it does not name); unknown keys are
# rejected. Units: metres, seconds, radians, grams. Example:
#   fluid: {viscosity: 60.0}       # a thinner liquid
