"""lsd stage (see DESIGN.md)."""
