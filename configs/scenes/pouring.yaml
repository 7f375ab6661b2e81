# The pouring scene (paper D.2): turn a cup of liquid about z to pour target_grams into a bowl.
# Every key is optional (code defaults); unknown keys are rejected. Units: metres, seconds, radians, grams.
spacing: 0.01              # [m] liquid rest spacing (kernel radius h = 2 x spacing; 1 g per particle)
resolution: 1.0            # particle resolution multiplier (2 = half the spacing, 8x the particles)
episode_steps: 360         # steps per episode (6 s at 60 steps/s)
cup_inner_radius: 0.045    # [m] radius of the cup's cavity
cup_height: 0.11           # [m] outer height of the cup, floor included
cup_wall: 0.015            # [m] side-wall thickness of the cup
cup_floor: 0.01            # [m] floor thickness of the cup
cup_elevation: 0.18        # [m] height of the upright cup's outer bottom above the ground
bowl_inner_radius: 0.09    # [m] radius of the bowl's opening
bowl_depth: 0.06           # [m] inner depth of the bowl
bowl_wall: 0.015           # [m] shell thickness of the bowl
bowl_x: -0.06              # [m] x of the bowl's axis (the cup's pivot, its outer lip on the bowl side, is at x = 0)
fill_height: 0.07          # [m] height of the liquid column in the upright cup (343 particles)
jitter: 0.02               # initial particle jitter, fraction of the spacing
target_grams_min: 75.0     # [g] smallest target mass (sampling and validation)
target_grams_max: 275.0    # [g] largest target mass
switch_grams: 5.0          # [g] width of the smooth (detached) loss switch at the target mass
settle_speed: 0.15         # [m/s] liquid outside the cup is settled below this speed
upright_angle: 0.1         # [rad] the cup is upright below this tilt
scripted_rate: 0.6         # [rad/s] tilt rate of the scripted controller
scripted_lead_grams: 30.0  # [g] the scripted controller turns back this much before the target
physics:
  timestep: 0.016666666666666666  # [s]
  iterations: 3                   # solver passes per step
  gravity: [0.0, -9.8, 0.0]       # [m/s^2]
  max_speed: 2.5                  # [m/s] speed cap after gravity (a 0.3 m fall reaches ~2.4 m/s)
  collision_substeps: 6           # a sub-step moves <= 7 mm, under half the 1.5 cm walls
  terms:
    pressure: true
    cohesion: false               # not needed for a pour
    surface_tension: false
    viscosity: true
    collisions: true
fluid:
  pressure: 4.0       # lambda_omega, dimensionless
  cohesion: 0.0       # lambda_c, dimensionless (term off)
  surface_tension: 0.0
  viscosity: 60.0     # lambda_v [1/s]
camera:
  width: 160          # [px]
  height: 120         # [px]
  fov_deg: 60.0       # [deg] vertical field of view
  eye: [-0.02, 0.22, 0.75]    # [m]
  target: [-0.02, 0.15, 0.0]  # [m]
  up: [0.0, 1.0, 0.0]
