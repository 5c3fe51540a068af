"""map stage (see DESIGN.md)."""
