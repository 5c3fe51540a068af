"""flight stage (see DESIGN.md)."""
