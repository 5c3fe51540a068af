"""COLMAP comparison (DESIGN §1.2, §5 "pycolmap check"): pycolmap reference reconstructions,
our pipeline on the same images exported as a COLMAP model, Sim(3) alignment, GTSfM-named
metrics and a report. pycolmap is imported only in this package (and the dataset importers)."""
