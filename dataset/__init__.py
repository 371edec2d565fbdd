"""rimr.dataset."""
