# Fluid parameters from another solver's liquid: SPlisHSPlasH (paper §5.1 used FleX), tested held out.
# python train.py identify-external --config configs/identify/splishsplash.yaml --out runs/identify_external
# Needs the optional extra: pip install 'spnets-gym[identify]' (pysplishsplash). See docs/identify.md.
# This preset is the code defaults of spnets_gym.identify_external.ExternalIdentifyConfig:
#   fitted: a dam break in the ladle scene's tank (a column 8 cm wide, 9 cm tall against the -x wall, the ladle
#           parked above), 240 frames (4 s), 1 cm spacing;
#   truth:  SPlisHSPlasH, DFSPH + Weiler-2018 viscosity + Akinci-2013 surface tension at Δt/8, at five
#           kinematic viscosities ν = 0.001 ... 0.1 m²/s;
#   fit:    λ_ω, λ_c and λ_v from the model's defaults (4, 0.1, 60), L1 on positions 5 steps ahead, batches from
#           the frames where the liquid moves (mean speed >= 2 cm/s), 300 Adam iterations;
#   held out: a wider, lower column (12 x 6 cm), 10-frame predictions at 1, 3 and 6 solver passes.
# Write here only values that differ from the code; unknown keys are rejected. Examples:
#   viscosities: [0.002, 0.02, 0.2]           # [m²/s]
#   solver: {surface_tension: 0.5}
#   held_out_overrides: {fill_length: 0.2, fill_depth: 0.04}
