"""Named presets: the top-level configs/ files, loaded by path."""

from __future__ import annotations

import importlib.util
import os
import sys

from vggt3_jax.config.schema import ModelConfig


def _preset_dir() -> str:
    """The preset files: the repository's top-level configs/ (source and editable installs) or their copy
    installed as vggt3_jax/presets (wheels). Loaded by path: no top-level `configs` package is installed,
    so nothing can clash with another package of that name, and vggt3_jax never imports it by name."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the vggt3_jax package
    for folder in (os.path.join(here, "presets"), os.path.join(os.path.dirname(here), "configs")):
        if os.path.isfile(os.path.join(folder, "vggt3_1b.py")):
            return folder
    raise RuntimeError(f"no preset folder next to {here} (expected ../configs or presets/)")


def list_presets() -> list[str]:
    return sorted(f[:-3] for f in os.listdir(_preset_dir()) if f.endswith(".py") and not f.startswith("_"))


def preset_module(name: str):
    """The preset file `configs/<name>.py` as a module (cached)."""
    names = list_presets()
    if name not in names:
        raise ValueError(f"unknown config preset {name!r}; available: {', '.join(names)}")
    key = f"vggt3_jax._presets.{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, os.path.join(_preset_dir(), f"{name}.py"))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        spec.loader.exec_module(mod)
    return sys.modules[key]


def preset(name: str, **kw) -> ModelConfig:
    """A named preset (tiny, vggt_1b, ...): `configs/<name>.py`'s config(**kw)."""
    return preset_module(name).config(**kw)
