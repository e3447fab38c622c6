"""Save / load converted parameters with orbax, so a 5 GB conversion happens once.

Layout of a saved model folder:
    vggt3_jax.json   {"format": "vggt3-jax", "version": 1, "config": ModelConfig.to_dict(),
                      "files": {path under params/: [bytes, CRC-32]}, "checksum": CRC-32 of config + files}
    params/          orbax (OCDBT) checkpoint of the NNX parameter tree
Both are written under a temporary name and renamed into place, so an interrupted save leaves no
half-written model. orbax's files carry no checksum of their own (a flipped byte loads as a wrong
weight, a cut file as a 150-line traceback), so every file's size and CRC-32 are recorded at save and
checked before orbax reads them, and the config and file list carry a checksum of their own: a damaged
file is one ValueError naming it. Folders saved before these existed are read unchecked.
"""

from __future__ import annotations

import json
import os
import sys
import zlib

import jax
import numpy as np
import orbax.checkpoint as ocp

from vggt3_jax.config.official import read_json_object
from vggt3_jax.io.atomic import replaced_dir, write_json

MARKER = "vggt3_jax.json"
FORMAT_VERSION = 1
_CHUNK = 1 << 24


def is_saved_model(path: str) -> bool:
    return os.path.isfile(os.path.join(path, MARKER))


def save_params(path: str, params, config_dict: dict, overwrite: bool = False) -> str:
    """Write `params` (a pytree of arrays) and the config to folder `path` atomically."""
    path = os.path.abspath(os.fspath(path))
    with replaced_dir(path, overwrite) as tmp:
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(os.path.join(tmp, "params"), params)
            ckptr.wait_until_finished()
        files = {rel: list(_size_crc(os.path.join(tmp, "params", rel))) for rel in _files(os.path.join(tmp, "params"))}
        write_json(os.path.join(tmp, MARKER), {"format": "vggt3-jax", "version": FORMAT_VERSION, "config": config_dict,
                                               "files": files, "checksum": _checksum(config_dict, files)})
    return path


def _files(root: str) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, n), root) for d, _, names in os.walk(root) for n in names)


def _size_crc(path: str) -> tuple[int, int]:
    crc, size = 0, 0
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            crc, size = zlib.crc32(chunk, crc), size + len(chunk)
    return size, crc


def _checksum(config: dict, files: dict) -> int:
    """CRC-32 of the config and file list as saved (a changed digit in the config would load a different model)."""
    return zlib.crc32(json.dumps({"config": config, "files": files}, sort_keys=True).encode())


def _meta(path: str) -> dict:
    marker = os.path.join(path, MARKER)
    meta = read_json_object(marker)
    if meta.get("format") != "vggt3-jax" or meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported saved-model format {meta.get('format')!r} v{meta.get('version')}")
    if not isinstance(meta.get("config"), dict) or not isinstance(meta.get("files", {}), dict):
        raise ValueError(f"{marker}: no config object; expected the file Model.save writes")
    if "checksum" in meta and meta["checksum"] != _checksum(meta["config"], meta.get("files", {})):
        raise ValueError(f"{marker}: damaged (its config or file list is not the one the save wrote); save the "
                         "model again")
    return meta


def read_saved_config(path: str) -> dict:
    return _meta(path)["config"]


def check_files(path: str) -> None:
    """Every file the save recorded is there, of its size and CRC-32 (a ValueError naming the first that is not)."""
    for rel, want in _meta(path).get("files", {}).items():
        full = os.path.join(path, "params", rel)
        if not (isinstance(want, list) and len(want) == 2) or os.path.isabs(rel) or ".." in rel.split(os.sep):
            raise ValueError(f"{os.path.join(path, MARKER)}: damaged file list (entry {rel!r})")
        if not os.path.isfile(full):
            raise ValueError(f"{full}: missing; the saved model is incomplete (save it again)")
        size = os.path.getsize(full)
        if size != want[0]:
            raise ValueError(f"{full}: {size} bytes, the save wrote {want[0]}; the saved model is truncated or "
                             "damaged (save it again)")
        if _size_crc(full)[1] != want[1]:
            raise ValueError(f"{full}: damaged (its CRC-32 is not the one the save recorded); save the model again")


def load_params(path: str, abstract_params):
    """Restore onto `abstract_params` (ShapeDtypeStructs, optionally with target shardings); check_files
    first (load_model does). Whatever orbax cannot read is one ValueError naming the folder."""
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=getattr(a, "sharding", None)),
                          abstract_params)
    try:
        with ocp.StandardCheckpointer() as ckptr:
            return ckptr.restore(os.path.join(os.path.abspath(path), "params"), target)
    except Exception as e:  # orbax and tensorstore raise many types (ValueError, plain Exception, ...)
        _drop_orbax_leftovers()
        while e.__cause__ is not None:  # the innermost error says what is wrong (tensorstore's own words)
            e = e.__cause__
        first = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), type(e).__name__)
        raise ValueError(f"{path}: the saved parameters cannot be read ({first[:300]}); save the model "
                         "again") from None


def _drop_orbax_leftovers() -> None:
    """After a failed restore, orbax's event loop is closed while tensorstore reads are still in flight:
    their callbacks and unawaited coroutines end as 'unraisable' errors that Python prints at random
    later (up to ~90 traceback lines after our one line). From then on those two kinds are dropped;
    every other unraisable error goes to the previous hook."""
    previous = sys.unraisablehook
    if getattr(previous, "_drops_orbax_leftovers", False):
        return

    def hook(u):
        closed_loop = isinstance(u.exc_value, RuntimeError) and str(u.exc_value) == "Event loop is closed"
        orbax_coroutine = "orbax" in getattr(getattr(u.object, "cr_code", None), "co_filename", "")
        if not (closed_loop or orbax_coroutine):
            previous(u)

    hook._drops_orbax_leftovers = True
    sys.unraisablehook = hook


def to_numpy_tree(tree):
    return jax.tree.map(np.asarray, tree)
