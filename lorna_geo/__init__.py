"""lorna_geo: vision-based safe landing for rotorcraft (after JPL's LORNA pipeline).

Sub-packages follow the pipeline stages of DESIGN.md: ``core`` (plain-numpy types),
``sim`` (terrain, renderer), ``sfm`` (structure from motion, stereo), ``map`` (rolling
multi-resolution OMG DEM), ``lsd`` (landing-site detection), ``flight`` (MAVLink autonomy),
``pipeline`` (the live runner) and ``dataset`` (the on-disk contract).
"""

__version__ = "0.1.0"
