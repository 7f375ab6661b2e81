# One liquid at five viscosities, λ_v found on the liquid's bulk motion. Two stages:
#   1. λ_ω and λ_c: one joint gradient fit of the five SPlisHSPlasH dam breaks (L1 loss, 5 frames, shared by every
#      truth), λ_v held at the default;
#   2. λ_v per truth: Brent's search in log λ_v on the moments loss (each frame's per-axis mean and spread of the
#      liquid) over 10 frames from every moving frame, λ_ω and λ_c held at stage 1's. Past ~5 frames the
#      rollout's gradient is no longer the loss's slope (the liquid is chaotic), so this stage uses none.
# The model's viscosity is implicit (backward Euler, 20 conjugate-gradient iterations a step), which can express
# the most viscous truths where the paper's capped blend cannot.
# python train.py identify-external --config configs/identify/splishsplash_search.yaml --out runs/identify_external_search
# Only what differs from configs/identify/splishsplash.yaml (the code defaults). docs/identify.md ("λ_v from the
# bulk motion") reports it.
parameters: [pressure, cohesion]
shared: [pressure, cohesion]
model_physics: {viscosity_iterations: 20, viscosity_solver: cg}
viscosity_search: {}          # the defaults: the moments loss over 10 frames, log λ_v in [1, 1e6]
