# λ_v alone per SPlisHSPlasH truth, for a model with the implicit viscosity and the paper's blurred-image loss.
# python train.py identify-external --config configs/identify/splishsplash_implicit.yaml --out runs/identify_external_implicit
# Only what differs from configs/identify/splishsplash.yaml (the code defaults). The second stage of a two-stage fit:
#   stage 1: configs/identify/splishsplash.yaml with shared: [pressure, cohesion] (one joint L1 fit of the five
#            truths) gives the liquid's λ_ω = 6.84 and λ_c = 0.465, held here;
#   stage 2: λ_v per truth, with the implicit viscosity (10 Jacobi sweeps a step, no cap; SPNetConfig
#            .viscosity_iterations), the projection loss at σ = 3 px, 10 frames ahead.
# docs/identify.md ("Why the gradient fits' λ_v do not order with ν") has the objective against λ_v that motivates
# it; configs/identify/splishsplash_search.yaml is the study whose λ_v do order.
scene:
  fluid: {pressure: 6.84, cohesion: 0.465}
parameters: [viscosity]
model_physics: {viscosity_iterations: 10}
loss: projection
sigma_px: 3.0
horizon: 10
learning_rate: 0.05
iterations: 150
batch_size: 4
