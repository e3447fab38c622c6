"""Files: atomic writes, on-disk arrays and spills, output sinks, exports (PLY, GLB, COLMAP, nerfstudio)."""
