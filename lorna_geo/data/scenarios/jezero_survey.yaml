description: Lawnmower survey at 100 m cruise altitude over the jezero terrain.
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 3.0
  crater_density_per_km2: 250.0
  crater_d_min_m: 3.0
  crater_d_max_m: 25.0
  rock_abundance_k: 0.05
trajectory:
  kind: lawnmower
  n_frames: 40
  altitude_m: 100.0
  speed_mps: 10.0
  survey_size_m: [20.0, 20.0]
  lane_spacing_m: 10.0
