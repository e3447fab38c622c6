"""Shared test helpers: fixture paths, weight assembly, the parity criterion."""

import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "fixtures")
SHARED = os.path.abspath(os.path.join(HERE, "..", "..", "shared"))
CASES = ("s3_70x70", "s3_42x70", "s1_70x70")
# XLA:CPU flags of every test process (conftest.py; the multi-host workers, which set their own device
# count). The tiny test models spend far longer in LLVM than in running: LLVM's optimisation level 0
# cuts the suite's compile-bound time by ~40% (measured). Semantics are unchanged (IEEE, no fast-math);
# benchmarks and users run XLA's default level.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"


def fixture_path(*parts):
    return os.path.join(FIXTURES, *parts)


def assemble_weights(name: str, out_path: str) -> str:
    """Official fixture weights = shared tensors + the fixture's own extra keys, as one safetensors file."""
    from safetensors.numpy import load_file, save_file

    sd = load_file(fixture_path("weights_shared.safetensors"))
    sd.update(load_file(fixture_path(f"{name}_extra.safetensors")))
    save_file(sd, out_path)
    return out_path


def load_case(fixture: str, case: str) -> dict:
    with np.load(fixture_path(fixture, f"{case}.npz")) as z:
        return dict(z)


def rel_err(got, ref) -> float:
    """max|got − ref| / max|ref|: the fixture READMEs' per-array criterion."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    assert got.shape == ref.shape, (got.shape, ref.shape)
    err = float(np.abs(got - ref).max() / np.abs(ref).max())
    return err if np.isfinite(got).all() else float("nan")  # a non-finite output is never within a bound




def compare_all(out: dict, ref: dict, tol, inputs=("images",)) -> dict:
    """Every array of the fixture (but its inputs) compared, NaN-safe: a NaN error fails.

    tol: a number or {key: bound}. Returns the errors.
    """
    missing = sorted(set(ref) - set(inputs) - set(out))
    assert not missing, f"fixture arrays never compared: {missing}"
    errs = {k: rel_err(out[k], ref[k]) for k in out}
    bound = tol if isinstance(tol, dict) else dict.fromkeys(errs, tol)
    bad = {k: e for k, e in errs.items() if not e <= bound[k]}  # `not <=` is True for NaN
    assert not bad, f"above the bound: {bad}"
    return errs
