# Catching scene (paper appendix D.2): a scripted source cup in the air dumps its liquid while moving left or
# right (switching direction once); the control is the x velocity of a target cup on the ground.
# Defaults of spnets_gym.scenes.catching.CatchingConfig. Every key is optional; unknown keys are rejected.
# Units: metres, seconds, radians. Note: a nested section given here replaces the code defaults of that
# section key by key, so physics.terms is listed in full (cohesion/surface tension off in this scene).
spacing: 0.01                # [m] rest spacing of the particles (1 g each); kernel radius = 2 × spacing
resolution: 1.0              # [-] particle resolution multiplier
episode_steps: 480           # [steps] 8 s at 60 Hz, long enough for every switch time
physics:
  timestep: 0.016666666666666666   # [s] 60 Hz
  iterations: 3              # [-] solver passes per step
  gravity: [0.0, -9.8, 0.0]  # [m/s²]
  terms:                     # which physics terms are computed
    pressure: true
    cohesion: false
    surface_tension: false
    viscosity: true
    collisions: true
  rest_fraction: 0.5         # [-] cohesion rest distance / h (unused: cohesion off)
  relaxation: 1.0            # [-] neighbour-count relaxation
  viscosity_limit: 1.0       # [-] cap of the viscosity blend factor (1 = convex update)
  max_speed: null            # [m/s] no speed cap
  correction_limit: 0.1      # [h] largest correction per solver pass
  collision_margin: 0.001    # [m] particles kept this far outside objects
  collision_normal_step: 0.001  # [m] SDF normal finite-difference step
  collision_substeps: 12     # [-] a falling particle (~3 m/s) moves ~4 mm per sub-step < half the 1 cm walls
  boundary_density: true     # solids contribute the density of the liquid they displace
  tension_timestep: 0.016666666666666666  # [s] cohesion/surface tension scale as (dt/this)^2 (null = per pass, the paper's form)
  tension_iterations: 3  # [-] ... and as (this/iterations) (null = the paper's form)
fluid:
  pressure: 4.0              # [-] λ_ω
  cohesion: 0.0              # [-] λ_c (off)
  surface_tension: 0.0       # [-] λ_s (off)
  viscosity: 60.0            # [1/s] λ_v
camera:
  width: 160                 # [px]
  height: 120                # [px]
  fov_deg: 60.0              # [deg] vertical field of view
  eye: [0.0, 0.3, 1.3]       # [m] camera centre (its x follows the target cup)
  target: [0.0, 0.25, 0.0]   # [m] look-at point
  up: [0.0, 1.0, 0.0]        # world up
  near: 0.01                 # [m] near plane
source_inner_radius: 0.04    # [m] source cup cavity radius
source_height: 0.1           # [m] source cup outer height
source_wall: 0.01            # [m] source cup wall and floor thickness
target_inner_radius: 0.08    # [m] target cup cavity radius
target_height: 0.1           # [m] target cup outer height (rim height above the ground)
target_wall: 0.01            # [m] target cup wall and floor thickness
fill_height: 0.07            # [m] liquid depth in the source cup
source_center_height: 0.5    # [m] height of the source cup's centre (its rotation pivot)
source_start_x: 0.0          # [m] source cup's initial x
source_speed: 0.1            # [m/s] source cup's x speed (reverses at the switch time)
tilt_angle: 0.9              # [rad] the source cup first tilts linearly to this angle...
tilt_time: 1.0               # [s] ...reached at this time,
rotation_rate: 0.2           # [rad/s] then keeps rotating at this rate...
max_rotation: 2.6            # [rad] ...up to this final tilt
target_start_x: 0.0          # [m] target cup's initial x
max_velocity: 0.5            # [m/s] limit of the control target_cup_velocity_x
switch_times: [3.3, 4.4, 5.6, 6.7]  # [s] switch times sampled when no variation is given (the paper's)
rotation_senses: [1]         # [-] rotation senses sampled: +1 = CCW (pours left, as in training), -1 = CW
loss_height_scale: 0.1       # [m] loss weight 1 / (1 + max(y - rim, 0) / scale)
settle_speed: 0.3            # [m/s] particles slower than this count as settled (termination)
ground_layer: 0.03           # [m] particles outside both cups below this height are on the ground
jitter: 0.05                 # [spacing] initial lattice jitter amplitude
