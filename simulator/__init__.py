"""rimr.simulator."""
