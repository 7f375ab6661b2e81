# Fluid-parameter identification on the ladle scene (paper §5.1, appendix D.1): the full study.
# python train.py identify --config configs/identify/ladle.yaml --out runs/identify
# This preset is the code defaults of spnets_gym.identify.IdentifyConfig: 1,920 particles, 3 solver passes,
# 9 truths (λ_c, λ_v) ∈ {0.05, 0.1, 0.15} × {30, 60, 90}, initial guesses ×(1.5, 0.6), both losses,
# 200 Adam iterations, B = 8, T = 2, a truth at half the model's Δt (see docs/identify.md).
# Write here only values that differ from the code; sections (scene:, truth:, noise:) merge key by key over
# the defaults and unknown keys are rejected. Example:
#   truth: {iterations: 6, substeps: 1}     # the other higher-fidelity truth
