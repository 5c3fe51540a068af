"""Live pipeline runner wiring sim, sfm, map, lsd and flight (DESIGN §2)."""
