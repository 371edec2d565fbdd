"""rimr.models."""
