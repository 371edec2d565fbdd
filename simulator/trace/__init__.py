"""Radar ray tracing: the tracer, its compiled kernels and numpy reference, the ray fan, ray-cast backends."""
