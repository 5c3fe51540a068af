# The 2015 JPL/UIUC landing-hazard challenge lander: 3.4 m base plate, four 0.5 m
# footpads at 90 degrees, belly 0.39 m above the footpad bottoms, slope limit 10 degrees.
name: jpl2015
footprint_radius_m: 1.7
max_slope_deg: 10.0
max_roughness_m: 0.39
footpad_radius_m: 0.25
n_footpads: 4
footpad_angle_deg: 45.0
max_uncertainty_m: 0.20
