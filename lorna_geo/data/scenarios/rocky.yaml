description: Rock field, Golombek rock abundance k = 0.15 (about the rockiest Viking/Pathfinder sites).
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 2.5
  rock_abundance_k: 0.15
trajectory:
  kind: cruise
  n_frames: 20
  altitude_m: 30.0
  speed_mps: 3.0
