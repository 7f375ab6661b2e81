# The pouring scene (paper D.2): turn a cup of liquid about z to pour target_grams into a bowl.
# This preset is the code defaults of spnets_gym.scenes.pouring.PouringConfig (every field, its unit and meaning:
# `python -c "import spnets_gym.scenes.pouring as m; help(m.PouringConfig)"`).
# Write here only values that differ from the code. Each key, at any depth, is merged over the scene's
# own defaults (a nested section such as `physics:` keeps every key it does not name); unknown keys are
# rejected. Units: metres, seconds, radians, grams. Example:
#   physics: {iterations: 4}       # the other physics keys keep PouringConfig's values
