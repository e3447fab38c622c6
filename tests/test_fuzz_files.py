"""Fuzzing the readers (issue 23.1): random byte flips and truncations of a valid `.pt`, `.safetensors`, PNG,
JPEG and saved model. Each damaged file is a clean refusal (a ValueError, the errors the command lines
print as one line, naming the file) or a correct load: equal to the original, except where the format
has no checksum and the damage is in what it decodes (a JPEG's entropy-coded data, a safetensors
tensor's own bytes: only those may differ). Never a crash: the cases run in a subprocess, so a
segfault fails the test and names the case; never another exception; the process's peak memory is
bounded. Fast tier: a seeded sample of 32 cases; the slow tier runs 420 more.

Run by hand: python tests/test_fuzz_files.py FORMAT FIRST COUNT VALID_FILE WORKDIR
"""

import io
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
FAST = {"pt": 8, "safetensors": 8, "png": 6, "jpeg": 6, "saved": 4}
SLOW = {"pt": 120, "safetensors": 100, "png": 80, "jpeg": 80, "saved": 40}
PEAK_MIB = {"saved": 600}  # a process with JAX and the tiny model; the others import no JAX
DEFAULT_PEAK_MIB = 300
COMMENT = b"ignored by every decoder " * 8  # a JPEG COM segment: damage inside it changes no pixel


def damage(raw: bytes, seed: int) -> tuple[bytes, list[int], bool]:
    """(damaged bytes, flipped positions, truncated): 1-4 flipped bytes, a cut, or both."""
    rng = np.random.default_rng(seed)
    kind = int(rng.integers(3))  # 0 flips, 1 a cut, 2 both
    out, flips, cut = bytearray(raw), [], False
    if kind in (0, 2):
        flips = sorted({int(p) for p in rng.integers(0, len(out), size=int(rng.integers(1, 5)))})
        for p in flips:
            out[p] ^= int(rng.integers(1, 256))
    if kind in (1, 2):
        n = int(rng.integers(0, len(out)))
        out, flips, cut = out[:n], [p for p in flips if p < n], True
    return bytes(out), flips, cut


# --- the worker: one format, a range of seeds, one JSON line per case ------------------------------

def _errors():
    return (ValueError, FileNotFoundError, ImportError)  # what the command lines print as one line


def _pt(path, valid, expected):
    from vggt3_jax.checkpoints.readers import read_state_dict

    sd = read_state_dict(path)
    got = {k: sd.get(k) for k in sd.keys()}
    expected = expected()
    same = got.keys() == expected.keys() and all(np.array_equal(got[k], expected[k]) and got[k].dtype ==
                                                 expected[k].dtype for k in got)
    return same or "loaded, but not the original tensors (every member is CRC-checked: nothing may differ)"


def _safetensors(path, valid, expected, flips):
    from vggt3_jax.checkpoints.readers import read_state_dict

    sd = read_state_dict(path)
    got = {k: sd.get(k) for k in sd.keys()}
    raw = open(valid, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    if any(p < 8 + n for p in flips):
        return True  # a header that still parses may describe other tensors: a clean load is all one can ask
    header, expected = json.loads(raw[8:8 + n]), expected()
    hit = {k for k, v in header.items() if k != "__metadata__"
           for p in flips if 8 + n + v["data_offsets"][0] <= p < 8 + n + v["data_offsets"][1]}
    bad = [k for k in expected if k not in hit and not (k in got and np.array_equal(got[k], expected[k]))]
    return not bad and got.keys() == expected.keys() or f"tensors whose bytes were not damaged differ: {bad[:3]}"


def _image(path, valid, expected, flips, cut, fmt):
    from vggt3_jax.data.images import decode_image

    img = decode_image(path)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        return f"decoded to {img.dtype} {img.shape}"
    raw = open(valid, "rb").read()
    start = raw.index(COMMENT) if fmt == "jpeg" else -1
    ignored = not cut and all(start <= p < start + len(COMMENT) for p in flips) and start >= 0
    if fmt == "png" or ignored:  # PNG: every chunk is CRC-checked and the pixels adler32-checked
        return np.array_equal(img, expected()) or "decoded, but not the original pixels"
    return True  # JPEG has no checksum: damaged entropy-coded data decodes to other pixels


def _saved(path, valid, expected):
    import vggt3_jax

    model = vggt3_jax.load_model(path, progress=False)
    cfg, params = expected()
    same = model.config == cfg and _params_equal(_flat(model), params)
    return same or "loaded, but not the saved model (the file list and config are checksummed)"


def _flat(model):
    from flax import nnx

    return {p: np.asarray(v[...]) for p, v in nnx.to_flat_state(nnx.state(model.module))}


def _params_equal(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _expected(fmt, valid):
    if fmt == "pt":
        with np.load(os.path.join(HERE, "fixtures", "torch_expected.npz")) as z:
            return dict(z)
    if fmt == "safetensors":
        from safetensors.numpy import load_file

        return load_file(valid)
    if fmt in ("png", "jpeg"):
        from vggt3_jax.data.images import decode_image

        return decode_image(valid)
    import vggt3_jax

    model = vggt3_jax.load_model(valid, progress=False)
    return model.config, _flat(model)


def _damaged_copy(fmt, valid, work, seed):
    """-> (path to load, flipped positions, truncated); a saved model: one of its files damaged."""
    if fmt != "saved":
        data, flips, cut = damage(open(valid, "rb").read(), seed)
        path = os.path.join(work, f"damaged_{seed}{os.path.splitext(valid)[1]}")
        open(path, "wb").write(data)
        return path, flips, cut
    path = os.path.join(work, f"damaged_{seed}")
    shutil.copytree(valid, path)
    files = sorted(os.path.relpath(os.path.join(d, n), path) for d, _, ns in os.walk(path) for n in ns)
    target = os.path.join(path, files[int(np.random.default_rng(seed + 10**6).integers(len(files)))])
    data, flips, cut = damage(open(target, "rb").read(), seed)
    open(target, "wb").write(data)
    return path, flips, cut


class _Lazy:
    """The original's contents, read the first time a damaged copy loads (most cases are refused)."""

    def __init__(self, fmt, valid):
        self.fmt, self.valid, self._value = fmt, valid, None

    def __call__(self):
        if self._value is None:
            self._value = _expected(self.fmt, self.valid)
        return self._value


def worker(fmt, first, count, valid, work):
    expected = _Lazy(fmt, valid)
    for seed in range(first, first + count):
        print(json.dumps({"start": seed}), flush=True)  # a crash is pinned on the last case started
        path, flips, cut = _damaged_copy(fmt, valid, work, seed)
        try:
            if fmt == "pt":
                verdict = _pt(path, valid, expected)
            elif fmt == "safetensors":
                verdict = _safetensors(path, valid, expected, flips)
            elif fmt in ("png", "jpeg"):
                verdict = _image(path, valid, expected, flips, cut, fmt)
            else:
                verdict = _saved(path, valid, expected)
            result = {"outcome": "loaded", "ok": verdict is True, "why": None if verdict is True else verdict}
        except _errors() as e:
            named = path in str(e) or os.path.basename(path) in str(e)
            result = {"outcome": "refused", "ok": named, "why": None if named else f"the file is not named: {e}"}
        except Exception as e:  # noqa: BLE001 - what the test is looking for: would be a traceback
            result = {"outcome": "unexpected", "ok": False, "why": f"{type(e).__name__}: {e}"}
        print(json.dumps({"seed": seed, "flips": flips, "cut": cut, **result}), flush=True)
        (shutil.rmtree if os.path.isdir(path) else os.remove)(path)
    peak = [int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0] / 1024
    print(json.dumps({"peak_mib": peak}), flush=True)


# --- the tests ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def valid_files(tmp_path_factory):
    """A valid file of each format, from the fixtures and the bundled demo model and photos."""
    from PIL import Image
    from safetensors.numpy import load_file, save_file
    from util import assemble_weights, fixture_path

    d = tmp_path_factory.mktemp("valid")
    weights = assemble_weights("vggt3_tiny", str(d / "tiny.safetensors"))
    small = dict(sorted(load_file(weights).items(), key=lambda kv: kv[1].size)[:12])  # header-heavy: ~2 KB
    save_file(small, str(d / "small.safetensors"))
    photo = os.path.join(ROOT, "vggt3_jax", "demo", "example", "view_00.png")
    buf = io.BytesIO()
    Image.open(photo).save(buf, "JPEG", quality=90)
    raw = buf.getvalue()  # a COM segment after SOI: FF FE, length, text
    raw = raw[:2] + b"\xff\xfe" + (len(COMMENT) + 2).to_bytes(2, "big") + COMMENT + raw[2:]
    (d / "photo.jpg").write_bytes(raw)
    return {"pt": fixture_path("torch_zip.pt"), "safetensors": str(d / "small.safetensors"), "png": photo,
            "jpeg": str(d / "photo.jpg"), "saved": _saved_model(weights, d / "saved")}


def _saved_model(weights, out):
    import vggt3_jax

    return vggt3_jax.load_model(weights, progress=False).save(str(out))


def run_cases(fmt, first, count, valid, work) -> list[dict]:
    os.makedirs(work, exist_ok=True)
    r = subprocess.run([sys.executable, os.path.abspath(__file__), fmt, str(first), str(count), valid, str(work)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    lines = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    started = [ln["start"] for ln in lines if "start" in ln]
    assert r.returncode == 0, (f"{fmt}: the process died (exit {r.returncode}) on seed "
                               f"{started[-1] if started else None}: {r.stderr[-2000:]}")
    cases = [ln for ln in lines if "seed" in ln]
    assert len(cases) == count, r.stderr[-2000:]
    bad = [c for c in cases if not c["ok"]]
    assert not bad, f"{fmt}: {len(bad)} of {count} cases: {bad[:5]}"
    peak = next(ln["peak_mib"] for ln in lines if "peak_mib" in ln)
    assert peak < PEAK_MIB.get(fmt, DEFAULT_PEAK_MIB), f"{fmt}: peak memory {peak:.0f} MiB"
    return cases


def test_the_errors_a_case_may_end_in_are_one_line_errors_of_the_command_lines():
    from vggt3_jax.cli.common import user_errors

    assert all(issubclass(e, user_errors()) for e in _errors())


@pytest.mark.parametrize("fmt", list(FAST))
def test_damaged_files_are_refused_or_read_correctly(fmt, valid_files, tmp_path):
    cases = run_cases(fmt, 0, FAST[fmt], valid_files[fmt], tmp_path)
    assert any(c["outcome"] == "refused" for c in cases)  # the sample does reach the checks


@pytest.mark.slow
@pytest.mark.parametrize("fmt", list(SLOW))
def test_damaged_files_are_refused_or_read_correctly_many(fmt, valid_files, tmp_path):
    cases = run_cases(fmt, FAST[fmt], SLOW[fmt], valid_files[fmt], tmp_path)
    outcomes = {o: sum(c["outcome"] == o for c in cases) for o in ("refused", "loaded")}
    assert outcomes["refused"] > 0, outcomes


if __name__ == "__main__":
    sys.path.insert(0, HERE)
    worker(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5])
