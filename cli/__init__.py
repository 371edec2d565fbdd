"""rimr.cli."""
