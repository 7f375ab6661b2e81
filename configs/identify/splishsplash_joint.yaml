# The SPlisHSPlasH study as one liquid at five viscosities: λ_ω and λ_c shared by every truth (one joint fit of
# the five dam breaks), λ_v one per truth, the model at two steps of Δt/2 a recorded frame.
# python train.py identify-external --config configs/identify/splishsplash_joint.yaml --out runs/identify_external_joint
# Only what differs from configs/identify/splishsplash.yaml (the code defaults). docs/identify.md reports it:
# the held-out Chamfer distance falls by 25-35 % at 3 passes (15-22 % with independent fits at one step a frame),
# and λ_v still does not order with ν (the fit's objective has no minimum below the viscosity cap).
shared: [pressure, cohesion]
model_substeps: 2
