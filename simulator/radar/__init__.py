"""The radar and its rig: rig presets, propagation paths -> IF samples, point targets, DCA1000 files."""
