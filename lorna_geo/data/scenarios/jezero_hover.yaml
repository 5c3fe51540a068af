description: Stereo hover at 10 m over the jezero terrain (verification altitude), small station-keeping jitter.
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 3.0
  crater_density_per_km2: 250.0
  crater_d_min_m: 3.0
  crater_d_max_m: 25.0
  rock_abundance_k: 0.05
camera: stereo
stereo: true
trajectory:
  kind: hover
  n_frames: 5
  altitude_m: 10.0
  hover_jitter_m: 0.05
