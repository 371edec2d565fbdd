"""Ray-cast backends behind one interface; get_backend() is the one place that chooses."""
