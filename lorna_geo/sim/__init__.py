"""sim stage (DESIGN §9): the world the tests and the demo fly in.

- :mod:`~lorna_geo.sim.terrain`: ``TerrainConfig``, ``Terrain``, ``generate_terrain``
  (fractal relief, D⁻² craters, Golombek rocks, albedo), ``load_challenge_terrain``,
  ``load_hirise_terrain``.
- :mod:`~lorna_geo.sim.ground_truth`: ``hazard_maps(dem, lander)`` — exact slope /
  roughness / safe maps (plane over the whole footprint disk).
- :mod:`~lorna_geo.sim.render`: ``Renderer`` (Open3D ray casting, Lambertian + shadows +
  albedo + noise, true depth), ``default_camera()``, ``stereo_camera()``.
- :mod:`~lorna_geo.sim.trajectory`: ``cruise``, ``lawnmower``, ``descent``, ``hover``,
  ``drift_priors``.
- :mod:`~lorna_geo.sim.scenarios`: presets in ``lorna_geo/data/scenarios``,
  ``load_scenario``, ``build_terrain``, ``simulate`` (behind ``lorna-geo simulate``).
"""
