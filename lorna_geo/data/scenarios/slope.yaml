description: Rough rolling terrain, RMS slope 8 deg over a 1 m baseline, some rocks.
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 8.0
  rock_abundance_k: 0.03
trajectory:
  kind: cruise
  n_frames: 20
  altitude_m: 30.0
  speed_mps: 3.0
