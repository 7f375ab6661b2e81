# The quick-start job: 2,744 particles (14³, 5 cm apart, 343 kg of water) fall 0.45 m into a 1.5 × 1.5 × 0.8 m box.
# Every key is optional; unknown keys are rejected. Units: metres, seconds.
block_particles: [14, 14, 14]
block_origin: [0.05, 0.45, 0.05]
box_size: [1.5, 1.5, 0.8]
steps: 240            # 4 s at 60 steps per second
frame_every: 2
fps: 30
video_format: mp4
physics:
  smoothing_radius: 0.1
  particle_spacing: 0.05
  timestep: 0.016666666666666666
  iterations: 3
  gravity: [0.0, -9.8, 0.0]
fluid:
  pressure: 4.0
  cohesion: 0.1
  surface_tension: 0.0
  viscosity: 60.0
