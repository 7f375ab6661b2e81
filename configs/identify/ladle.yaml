# Fluid-parameter identification on the ladle scene (paper §5.1, appendix D.1).
# Schema: spnets_gym.identify.IdentifyConfig (every key optional; unknown keys are rejected).
# python train.py identify --config configs/identify/ladle.yaml --out runs/identify
scene:                  # the model: LadleConfig (configs/scenes/ladle.yaml); 1,920 particles, 3 solver iterations
  resolution: 1.0
truth:                  # the ground truth, simulated at a higher fidelity than the model and cached
  frames: 620           # the paper's sequence length
  iterations: 3         # solver passes (the model's 3); 6 is the other higher-fidelity choice (docs/identify.md)
  substeps: 2           # half the model's Δt: 2 sub-steps per recorded frame
  dtype: float64
  storage_dtype: float32
  seed: 0
parameters: [cohesion, viscosity]
truths:                 # (λ_c, λ_v) ∈ {0.05, 0.1, 0.15} × {30, 60, 90}
  - [0.05, 30.0]
  - [0.05, 60.0]
  - [0.05, 90.0]
  - [0.10, 30.0]
  - [0.10, 60.0]
  - [0.10, 90.0]
  - [0.15, 30.0]
  - [0.15, 60.0]
  - [0.15, 90.0]
sequences: []           # indices into truths; empty = all 9
initial_factor: [1.5, 0.6]   # initial guess = truth × factor (λ_c 50 % high, λ_v 40 % low)
losses: [l1, projection]
iterations: 200
batch_size: 8           # B
horizon: 2              # T
learning_rate: 0.01     # Adam on log λ
velocity_weight: 1.0    # [s] L1 = mean|ΔP| + w·mean|ΔV|
sigma_px: 1.0           # [px] Gaussian of the soft images
noise:                  # corruption of the observations (robustness studies)
  position_noise: 0.0   # [m]
  velocity_noise: 0.0   # [m/s]
  drop_fraction: 0.0    # [-]
  pixel_noise: 0.0      # [-] on the soft image
seed: 0
dtype: float32
cache_dir: .cache/spnets_gym/sequences
