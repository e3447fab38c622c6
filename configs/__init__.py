"""Named model presets, one file each (`config(**kw) -> ModelConfig`), loaded by path through
`vggt3_jax.config.preset(name)`; installed in wheels as `vggt3_jax/presets`, never as a top-level
`configs` package."""
