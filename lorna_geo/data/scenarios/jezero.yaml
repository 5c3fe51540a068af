description: Jezero-like plain, Golombek rock abundance k = 0.05, gentle relief, a few craters.
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 3.0
  crater_density_per_km2: 250.0
  crater_d_min_m: 3.0
  crater_d_max_m: 25.0
  rock_abundance_k: 0.05
trajectory:
  kind: cruise
  n_frames: 20
  altitude_m: 30.0
  speed_mps: 3.0
