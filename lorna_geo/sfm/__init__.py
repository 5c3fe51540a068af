"""sfm stage (see DESIGN.md)."""
