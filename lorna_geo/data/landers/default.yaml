# DESIGN §7 default lander: a Mars-helicopter-class vehicle.
name: default
footprint_radius_m: 1.0
max_slope_deg: 10.0
max_roughness_m: 0.10
footpad_radius_m: 0.0
n_footpads: 0
max_uncertainty_m: 0.10
