description: Real HiRISE DTM crop (rugged, about 71 m x 121 m) resampled to 0.1 m, procedural albedo.
source: hirise
dem_path: mars_hirise_dtm_crop/mars_dtm.npy
terrain:
  resolution_m: 0.1
trajectory:
  kind: cruise
  heading_deg: 90.0
  yaw_deg: 90.0
  n_frames: 15
  altitude_m: 40.0
  speed_mps: 3.0
