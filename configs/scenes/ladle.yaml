# Ladle scene (paper appendix D, Fig. 2): liquid rests in a tank; a scripted ladle scoops some and pours it back.
# Used to identify the fluid parameters (cohesion, viscosity). Every key is optional; unknown keys are rejected.
# Units: metres, seconds, degrees. These are the code defaults of LadleConfig.
spacing: 0.01              # [m] particle rest spacing at resolution 1 (kernel radius h = 2 × spacing); 1 g per particle
resolution: 1.0            # [-] particle resolution multiplier (2 = half the spacing, 8x the particles)
episode_steps: 620         # [steps] the script's length (10.3 s at 60 steps per second)
tank_inner_size: [0.20, 0.10, 0.12]   # [m] tank cavity: width x, depth y (floor to rim), length z
tank_wall: 0.01            # [m] tank wall and floor thickness
fill_depth: 0.08           # [m] initial liquid depth above the tank floor (1,920 particles)
bowl_radius: 0.03          # [m] inner radius of the ladle's hemispherical bowl
ladle_wall: 0.01           # [m] ladle bowl shell thickness
handle_radius: 0.005       # [m] half the side of the handle's square section (= half the collar height)
handle_length: 0.25        # [m] length of the handle's axis
handle_angle_deg: 75.0     # [deg] handle tilt above the horizontal
jitter: 0.01               # [fraction of spacing] uniform jitter of the initial lattice
# Ladle keyframes [step, x [m], bottom_y [m], tilt [deg]]; cosine-eased in between, held after the last.
# (x, bottom_y): lowest point of the upright bowl; tilt about world z through the bowl centre (+: pours towards -x).
script:
  - [0.0, -0.05, 0.14, 0.0]      # above the liquid, settle
  - [40.0, -0.05, 0.14, 0.0]
  - [140.0, -0.05, 0.013, 0.0]   # descend, rim under the surface
  - [240.0, 0.0, 0.013, 0.0]     # sweep along +x
  - [340.0, 0.0, 0.14, 0.0]      # lift with liquid in the bowl
  - [380.0, 0.0, 0.14, 0.0]      # hold
  - [460.0, -0.02, 0.14, 115.0]  # tilt, pour back
  - [540.0, -0.02, 0.14, 115.0]  # hold
  - [620.0, -0.05, 0.14, 0.0]    # return upright
physics:
  timestep: 0.016666666666666666   # [s] 60 steps per second
  iterations: 3                    # [-] solver passes per step
  gravity: [0.0, -9.8, 0.0]        # [m/s²]
  rest_fraction: 0.5               # [-] cohesion rest distance / h
  relaxation: 1.0                  # [-] neighbour-count relaxation
  viscosity_limit: 1.0             # [-] cap of the viscosity blend factor (1: keeps λ_v = 30–90 identifiable)
  max_speed: 1.5                   # [m/s] speed cap after gravity (2.5 cm per step)
  correction_limit: 0.1            # [fraction of h] cap of one solver pass's correction
  collision_margin: 0.001          # [m] particles are kept this far outside objects
  collision_normal_step: 0.001     # [m] SDF normal finite-difference step
  collision_substeps: 6            # [-] sweep sub-steps: 2.5 cm / 6 = 4.2 mm < half the thinnest wall (1 cm)
  boundary_density: true           # walls contribute the density of the liquid they displace
  tension_timestep: 0.016666666666666666  # [s] cohesion/surface tension scale as (dt/this)^2 (null = per pass, the paper's form)
  tension_iterations: 3  # [-] ... and as (this/iterations) (null = the paper's form)
  terms:                           # which physics terms are computed (surface tension is off via fluid.surface_tension = 0)
    pressure: true
    cohesion: true
    surface_tension: true
    viscosity: true
    collisions: true
fluid:
  pressure: 4.0          # [-] λ_ω
  cohesion: 0.1          # [-] λ_c (paper: 0.05–0.15 for identification)
  surface_tension: 0.0   # [-] λ_s, off
  viscosity: 60.0        # [1/s] λ_v (paper: 30–90 for identification)
camera:                  # the paper's identification camera: horizontal, from the side
  width: 160             # [px]
  height: 120            # [px]
  fov_deg: 40.0          # [deg] vertical field of view
  eye: [0.0, 0.14, 0.75] # [m]
  target: [0.0, 0.14, 0.0]  # [m]
  up: [0.0, 1.0, 0.0]
  near: 0.01             # [m]
