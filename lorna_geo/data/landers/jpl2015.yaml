# The 2015 JPL/UIUC landing-hazard challenge lander: 3.4 m base plate, four 0.5 m
# footpads at 90 degrees, belly 0.39 m above the footpad bottoms, slope limit 10 degrees.
# The pads are centred on the plate rim, so the envelope that can touch the ground has a
# radius of 1.7 + 0.25 = 1.95 m.
name: jpl2015
footprint_radius_m: 1.7
max_slope_deg: 10.0
max_roughness_m: 0.39
footpad_radius_m: 0.25
n_footpads: 4
footpad_angle_deg: 45.0
max_uncertainty_m: 0.20
# Detector margins, tuned once on both challenge sets together (one parameter set, see
# tools/score_challenge.py): the 0.2 m challenge DEM is built from a 0.1 m model and
# flattens rock tops and the pad-scale relief that tilts the lander, so the detector uses
# slope <= 10 - 1.375 = 8.625 deg and belly clearance <= 0.39 - 0.07 = 0.32 m. Ground
# truth (sim) always uses the physical limits.
slope_margin_deg: 1.375
roughness_margin_m: 0.07
