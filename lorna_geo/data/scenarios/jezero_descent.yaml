description: Stereo descent over the jezero terrain from 40 m to 5 m (thesis rig f = 256 px, b = 0.10 m).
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
  kind: descent
  n_frames: 15
  altitude_m: 40.0
  end_altitude_m: 5.0
