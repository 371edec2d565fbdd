"""What the radar looks at: meshes and their sidecars, materials, scenes, scenarios, procedural assets."""
