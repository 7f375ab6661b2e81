# The catching scene (paper D.2): catch the stream of a moving, dumping cup in a cup on the ground.
# This preset is the code defaults of spnets_gym.scenes.catching.CatchingConfig (every field, its unit and meaning:
# `python -c "import spnets_gym.scenes.catching as m; help(m.CatchingConfig)"`).
# Write here only values that differ from the code. Each key, at any depth, is merged over the scene's
# own defaults (a nested section such as `physics:` keeps every key it does not name); unknown keys are
# rejected. Units: metres, seconds, radians, grams. Example:
#   rotation_senses: [1, -1]       # train on both pouring directions
