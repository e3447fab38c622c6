"""Named model presets: `vggt3_jax.config.preset(name)` imports `configs.<name>` and calls `config()`."""
