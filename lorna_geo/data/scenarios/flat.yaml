description: Flat plane at z = 0 with a textured albedo; no relief, craters or rocks.
terrain:
  size_m: 150.0
  resolution_m: 0.1
  rms_slope_deg: 0.0
trajectory:
  kind: cruise
  n_frames: 20
  altitude_m: 30.0
  speed_mps: 3.0
