description: Densely cratered plain (N(>D) ∝ D^-2 from 2 m to 40 m), few rocks.
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 2.0
  crater_density_per_km2: 2000.0
  crater_d_min_m: 2.0
  crater_d_max_m: 40.0
  rock_abundance_k: 0.02
trajectory:
  kind: cruise
  n_frames: 20
  altitude_m: 40.0
  speed_mps: 3.0
