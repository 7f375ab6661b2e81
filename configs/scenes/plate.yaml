# The plate scene (paper appendix D.2): tilt a plate so its liquid lands in the target bowl (1 of 8).
# These are the code defaults (spnets_gym/scenes/plate.py, PlateConfig); every key is optional and
# unknown keys are rejected. Units: metres, seconds, radians.
spacing: 0.01             # [m] particle rest spacing (kernel radius h = 2 x spacing); 1 g of water per particle
resolution: 1.0           # [-] particle resolution multiplier (2 = half the spacing, 8x the particles)
episode_steps: 150        # [steps] episode length (2.5 s at 60 steps/s)
plate_radius: 0.12        # [m] outer radius of the plate
plate_thickness: 0.01     # [m] disc thickness, also the rim width
plate_rim_height: 0.005   # [m] rim height above the plate's top face
plate_height: 0.25        # [m] height of the level plate's top face; it pivots about the disc's centre
bowl_ring_radius: 0.22    # [m] distance of each bowl's axis from the plate's axis (bowl k at angle 2*pi*k/8 from +x towards +z)
bowl_inner_radius: 0.07   # [m] radius of a bowl's opening
bowl_depth: 0.07          # [m] inner depth of a bowl (rim plane to inner bottom)
bowl_wall: 0.01           # [m] bowl shell thickness
bowl_segments: 24         # [-] polyline resolution of the bowl profile's arcs (sections per full turn)
block: [5, 4, 5]          # [particles] initial liquid lattice (x, up, z) on the plate's centre: 100 particles = 100 g
jitter: 0.05              # [fraction of spacing] uniform jitter of the initial particles
loss_height: null         # [m] height of the loss's target point above the target bowl; null = the bowls' rim plane
settle_speed: 0.05        # [m/s] termination: particles slower than this count as settled
script_dip_angle: 0.6     # [rad] scripted controller: tilt of the dip towards the target bowl
script_hold_time: 0.3     # [s] scripted controller: time the dip is held before returning upright
script_gain: 20.0         # [1/s] scripted controller: proportional gain of the angle tracking
script_rest_time: 0.3     # [s] scripted controller: time level between dips (the cycle repeats)
physics:
  timestep: 0.016666666666666666  # [s] 60 steps per second
  iterations: 3           # [-] constraint-solver passes per step
  gravity: [0.0, -9.8, 0.0]  # [m/s^2] y is up
  terms:                  # which physics terms are computed
    pressure: true
    cohesion: true
    surface_tension: false  # not needed here (off)
    viscosity: true
    collisions: true
  rest_fraction: 0.5      # [-] cohesion rest distance as a fraction of h
  relaxation: 1.0         # [-] neighbour-count relaxation of the corrections
  viscosity_limit: 0.5    # [-] cap of the viscosity blend factor
  max_speed: null         # [m/s] speed cap after gravity (null = none)
  correction_limit: 0.1   # [fraction of h] cap on one solver pass's correction of a particle
  collision_margin: 0.001 # [m] particles are kept this far outside objects
  collision_normal_step: 0.001  # [m] finite-difference step of the SDF normals
  collision_substeps: 8   # [-] collision sweep sub-steps: < 5 mm (half the 1 cm walls) per sub-step at 2.5 m/s
  boundary_density: true  # solids contribute the density of the liquid they displace
  tension_timestep: 0.016666666666666666  # [s] cohesion/surface tension scale as (dt/this)^2 (null = per pass, the paper's form)
  tension_iterations: 3  # [-] ... and as (this/iterations) (null = the paper's form)
fluid:
  pressure: 4.0           # [-] lambda_omega (1 = Newton step on the rest lattice)
  cohesion: 0.2           # [-] lambda_c (cohesive: keeps the small puddle together)
  surface_tension: 0.0    # [-] lambda_s (off)
  viscosity: 120.0        # [1/s] lambda_v (the paper's upper value; capped by viscosity_limit)
camera:
  width: 160              # [px]
  height: 120             # [px]
  fov_deg: 60.0           # [deg] vertical field of view
  eye: [0.0, 0.75, 0.75]  # [m] camera centre
  target: [0.0, 0.05, 0.0]  # [m] look-at point
  up: [0.0, 1.0, 0.0]     # world up
  near: 0.01              # [m] near plane
