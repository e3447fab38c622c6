"""Bad files cannot hurt (issue 23.1): each damaged or hostile file a user can hand the command lines ends
in one line naming it and exit code 2, never a traceback, and images are refused from their header
before a byte is decoded (five 40 B - 2 MB files that each decode to 2.9-5.8 GB)."""

import io
import json
import os
import shutil
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
from PIL import Image
from util import assemble_weights

from vggt3_jax.cli import infer as cli
from vggt3_jax.data.images import MAX_PIXELS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIDE = 16383  # under the 16384-pixel side limit (and WebP's own maximum): only the pixel count refuses it


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(path, w, h):
    """A 1-bit gray PNG of zeros: ~32 KB that decode to w·h pixels (×3 bytes once RGB)."""
    z, row = zlib.compressobj(9), bytes(1 + (w + 7) // 8)
    data = b"".join(z.compress(row) for _ in range(h)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", data) + _chunk(b"IEND", b""))


def tiff_bomb(path, w, h):
    """A 1-bit TIFF, one deflated strip of zeros."""
    data = zlib.compress(bytes((w + 7) // 8 * h), 9)
    tags = [(256, 4, w), (257, 4, h), (258, 3, 1), (259, 3, 8), (262, 3, 1), (273, 4, 8 + 2 + 12 * 9 + 4),
            (277, 3, 1), (278, 4, h), (279, 4, len(data))]
    ifd = struct.pack("<H", len(tags)) + b"".join(
        struct.pack("<HHI", tag, kind, 1) + (struct.pack("<HH", v, 0) if kind == 3 else struct.pack("<I", v))
        for tag, kind, v in tags) + struct.pack("<I", 0)
    path.write_bytes(b"II*\0" + struct.pack("<I", 8) + ifd + data)


def bmp_bomb(path, w, h):
    """An RLE8 BMP: runs of 255 zeros per row."""
    row = b"".join(bytes((min(255, w - x), 0)) for x in range(0, w, 255)) + b"\0\0"
    data = row * h + b"\0\1"
    info = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 8, 1, len(data), 2835, 2835, 2, 0)
    off = 14 + len(info) + 8
    path.write_bytes(b"BM" + struct.pack("<IHHI", off + len(data), 0, 0, off) + info + b"\0\0\0\0\xff\xff\xff\0"
                     + data)


def jpeg_bomb(path, w, h):
    """An 8×8 JPEG whose frame header claims w×h (libjpeg fills the missing rows: it decodes w·h)."""
    buf = io.BytesIO()
    Image.new("L", (8, 8), 128).save(buf, "JPEG", quality=90)
    raw = bytearray(buf.getvalue())
    struct.pack_into(">HH", raw, raw.index(b"\xff\xc0") + 5, h, w)
    path.write_bytes(bytes(raw))


def webp_bomb(path, w, h):
    """A 40-byte lossless WebP whose header claims w×h (libwebp decodes w·h RGBA: 5.8 GB peak)."""
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), (1, 2, 3)).save(buf, "WEBP", lossless=True)
    raw = bytearray(buf.getvalue())
    at = raw.index(b"VP8L") + 9  # after the chunk header and the 0x2f signature: 14 + 14 bits of size - 1
    bits = struct.unpack_from("<I", raw, at)[0] & ~((1 << 28) - 1)
    struct.pack_into("<I", raw, at, bits | (w - 1) | ((h - 1) << 14))
    path.write_bytes(bytes(raw))


BOMBS = {"png": png_bomb, "tiff": tiff_bomb, "bmp": bmp_bomb, "jpg": jpeg_bomb, "webp": webp_bomb}

_READ_ALL = """
import json, sys
from PIL import Image
if sys.argv[1] == "off":
    Image.MAX_IMAGE_PIXELS = None  # as some libraries set it: our own limit must still hold
from vggt3_jax.data.images import InputError, read_image
out = {}
for path in sys.argv[2:]:
    try:
        out[path] = "decoded %s" % (read_image(path).shape,)
    except InputError as e:
        out[path] = str(e)
peak = [int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0]  # KiB, this exec's
print(json.dumps({"messages": out, "peak_mib": peak / 1024}))
"""


@pytest.mark.parametrize("pillow_limit", ["on", "off"])
def test_image_bombs_are_refused_from_the_header(tmp_path, pillow_limit):
    """Each format's bomb is refused with one line giving its size, in a process that stays small
    (decoding any one of them peaks at 2.9 GB, the WebP at 5.8 GB), whether or not Pillow's own
    limit is set."""
    paths = []
    for ext, make in BOMBS.items():
        make(tmp_path / f"bomb.{ext}", SIDE, SIDE)
        paths.append(str(tmp_path / f"bomb.{ext}"))
    assert max(os.path.getsize(p) for p in paths) < 3 * 2**20 and SIDE * SIDE > MAX_PIXELS
    r = subprocess.run([sys.executable, "-c", _READ_ALL, pillow_limit, *paths], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    for p in paths:
        assert got["messages"][p].startswith(f"{p}: ") and "expected at most 16384 pixels per side and 178,956,970" \
            in got["messages"][p], got["messages"][p]
    assert got["peak_mib"] < 300, got


def test_an_image_bomb_through_the_cli_is_one_line(tmp_path, capsys):
    """The issue's case: a 1.1 MB 20000×20000 PNG."""
    png_bomb(tmp_path / "big.png", 20000, 20000)
    code = cli.main([str(tmp_path / "big.png"), "--checkpoint", "demo", "--output", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and "big.png: 400,000,000 pixels; expected at most" in err, err
    assert not (tmp_path / "out").exists()


def test_a_file_of_another_format_than_its_name_is_refused(tmp_path):
    from vggt3_jax.data.images import InputError, read_image

    Image.new("RGB", (4, 4)).save(tmp_path / "x.png")
    shutil.copy(tmp_path / "x.png", tmp_path / "x.bmp")
    with pytest.raises(InputError, match=r"x\.bmp: not a readable BMP image \(it holds a PNG file\)"):
        read_image(str(tmp_path / "x.bmp"))


# --- checkpoints, configs and saved models, through the command line -------------------------------------

@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return assemble_weights("vggt3_tiny", str(tmp_path_factory.mktemp("w") / "w.safetensors"))


@pytest.fixture(scope="module")
def saved(weights, tmp_path_factory):
    import vggt3_jax

    return vggt3_jax.load_model(weights, progress=False).save(str(tmp_path_factory.mktemp("s") / "saved"))


def _convert(capsys, tmp_path, *argv) -> str:
    """`infer.py convert ...` must fail with one line, exit 2 and nothing written; -> the line."""
    out = tmp_path / "converted"
    code = cli.main(["convert", *map(str, argv[:1]), str(out), *map(str, argv[1:])])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("converting", "\r"))]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    assert not out.exists()
    return lines[0]


def _hub(tmp_path, weights, config: bytes) -> str:
    folder = tmp_path / "hub"
    folder.mkdir()
    shutil.copy(weights, folder / "model.safetensors")
    (folder / "config.json").write_bytes(config)
    return str(folder)


@pytest.mark.parametrize("config,why", [
    (b"[1, 2]", "holds an array, not a JSON object"),
    (b'{"intermediate_layer_idx": 5}', "intermediate_layer_idx=5: expected a list of whole numbers"),
    (b'{"depth": "24"}', 'depth="24": expected a whole number'),
    (b'{"global_attn_class": [3]}', "global_attn_class=[3]: expected an object"),
    ('{"name": "caf\xe9"}'.encode("latin-1"), "not UTF-8 text (byte 13)"),
    (b'{"img_size": 518,', "is not valid JSON"),
])
def test_a_damaged_config_json_is_named(tmp_path, capsys, weights, config, why):
    folder = _hub(tmp_path, weights, config)
    assert f"{folder}/config.json" in _convert(capsys, tmp_path, folder) and why in _convert(capsys, tmp_path, folder)
    (tmp_path / "c.json").write_bytes(config)  # the same file as --config
    line = _convert(capsys, tmp_path, weights, "--config", tmp_path / "c.json")
    assert "c.json" in line and (why in line or "expected our ModelConfig JSON" in line), line


def _saved_copy(tmp_path, saved, damage) -> str:
    folder = str(tmp_path / "model")
    shutil.copytree(saved, folder)
    data = os.path.join(folder, "params", max(json.load(open(os.path.join(saved, "vggt3_jax.json")))["files"].items(),
                                               key=lambda kv: kv[1][0])[0])
    damage(folder, data)
    return folder


def _cut(folder, data):
    os.truncate(data, 1000)


def _flip(folder, data):
    raw = bytearray(open(data, "rb").read())
    raw[len(raw) // 2] ^= 0x10
    open(data, "wb").write(bytes(raw))


def _old_format(folder):
    """The folder as saved before the file list and checksum existed (read unchecked)."""
    meta = json.load(open(os.path.join(folder, "vggt3_jax.json")))
    del meta["files"], meta["checksum"]
    json.dump(meta, open(os.path.join(folder, "vggt3_jax.json"), "w"))
    return meta


def _unlisted(folder, data):  # orbax itself finds the damage
    _old_format(folder)
    os.truncate(data, 1000)


def _marker(text):
    return lambda folder, data: open(os.path.join(folder, "vggt3_jax.json"), "w").write(text)


def _config_value(folder, data, checked=False):
    meta = json.load(open(os.path.join(folder, "vggt3_jax.json"))) if checked else _old_format(folder)
    meta["config"]["aggregator"]["bogus"] = 1
    json.dump(meta, open(os.path.join(folder, "vggt3_jax.json"), "w"))


@pytest.mark.parametrize("damage,why", [
    (_cut, "1000 bytes, the save wrote"),
    (_flip, "damaged (its CRC-32 is not the one the save recorded)"),
    (_unlisted, "the saved parameters cannot be read (OUT_OF_RANGE"),
    (_marker('{"format": "vggt3-jax", "vers'), "vggt3_jax.json is not valid JSON"),
    (_marker("[1]"), "vggt3_jax.json: holds an array"),
    (_config_value, "vggt3_jax.json: AggregatorConfig.__init__() got an unexpected keyword argument 'bogus'"),
    (lambda f, d: _config_value(f, d, checked=True), "vggt3_jax.json: damaged (its config or file list is not"),
])
def test_a_damaged_saved_model_is_named(tmp_path, capsys, saved, damage, why):
    folder = _saved_copy(tmp_path, saved, damage)
    line = _convert(capsys, tmp_path, folder)
    assert folder in line and why in line, line


def test_a_truncated_saved_model_is_one_line_in_a_real_process(tmp_path, saved):
    """orbax reads with threads of its own: nothing of theirs reaches stderr at exit (it was 151 lines)."""
    folder = _saved_copy(tmp_path, saved, _unlisted)
    r = subprocess.run([sys.executable, os.path.join(ROOT, "infer.py"), "convert", folder, str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("converting", "\r"))]
    assert r.returncode == 2 and len(lines) == 1 and "cannot be read" in lines[0], r.stderr


def test_a_saved_model_still_loads_and_its_file_list_is_written(saved):
    import vggt3_jax

    meta = json.load(open(os.path.join(saved, "vggt3_jax.json")))
    assert meta["files"] and all(os.path.getsize(os.path.join(saved, "params", f)) == n
                                 for f, (n, _) in meta["files"].items())
    assert vggt3_jax.load_model(saved, progress=False).config.name == "tiny_ttt"


def _pt(tmp_path, name, keys, storage_key=lambda i: str(i)) -> str:
    """A zip .pt of float32 tensors {key: [2]} written without torch (the pickle torch.save writes)."""
    import collections
    import types

    torch, utils = types.ModuleType("torch"), types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*a):
        raise AssertionError

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2, torch.FloatStorage = _rebuild_tensor_v2, type("FloatStorage", (), {"__module__": "torch"})

    class Storage:
        def __init__(self, i):
            self.i = i

    class Tensor:
        def __init__(self, i):
            self.storage = Storage(i)

        def __reduce__(self):
            return _rebuild_tensor_v2, (self.storage, 0, (2,), (1,), False, collections.OrderedDict())

    import pickle

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            return ("storage", torch.FloatStorage, storage_key(obj.i), "cpu", 2) if isinstance(obj, Storage) else None

    buf = io.BytesIO()
    saved_modules = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules.update({"torch": torch, "torch._utils": utils})
    try:
        Pickler(buf, protocol=2).dump(collections.OrderedDict((k, Tensor(i)) for i, k in enumerate(keys)))
    finally:
        for k, v in saved_modules.items():
            sys.modules.pop(k) if v is None else sys.modules.__setitem__(k, v)
    import zipfile

    with zipfile.ZipFile(tmp_path / name, "w") as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", "little")
        for i in range(len(keys)):
            z.writestr(f"archive/data/{i}", np.zeros(2, np.float32).tobytes())
    return str(tmp_path / name)


def test_bad_checkpoint_files_are_named(tmp_path, capsys, weights):
    from util import fixture_path

    raw = open(weights, "rb").read()
    (tmp_path / "cut.safetensors").write_bytes(raw[: len(raw) // 2])
    bad_header = bytearray(raw)
    bad_header[3] ^= 0xFF
    (tmp_path / "header.safetensors").write_bytes(bytes(bad_header))
    cases = [
        (_pt(tmp_path, "intkey.pt", ["a", 7]), "intkey.pt: tensor names must be strings, got 7"),
        (_pt(tmp_path, "nokey.pt", ["a", "b"], lambda i: str(i + 5)), "nokey.pt: storage 5 is missing"),
        (fixture_path("torch_legacy.pt"), "torch_legacy.pt is a legacy (non-zip) PyTorch checkpoint; reading it "
                                          "needs torch"),
        (tmp_path / "cut.safetensors", "cut.safetensors: not a readable safetensors file"),
        (tmp_path / "header.safetensors", "header.safetensors: not a readable safetensors file"),
    ]
    for path, why in cases:
        assert why in _convert(capsys, tmp_path, path), path


# --- a reconstruction folder for `infer.py view` ------------------------------------------------------

def _predictions(tmp_path) -> str:
    """The smallest folder `Reconstruction.open` takes: predictions/ with frames.json and per-view arrays."""
    pred = tmp_path / "rec" / "predictions"
    pred.mkdir(parents=True)
    frames = [{"name": f"v{i}.png", "source": f"v{i}.png", "orig_hw": [14, 14], "offset_xy": [0.0, 0.0],
               "scale_xy": [1.0, 1.0]} for i in range(2)]
    (pred / "frames.json").write_text(json.dumps({"frames": frames}))
    for key, shape in (("images", (2, 3, 14, 14)), ("depth", (2, 14, 14, 1)), ("depth_conf", (2, 14, 14)),
                       ("extrinsic", (2, 3, 4)), ("intrinsic", (2, 3, 3)), ("pose_enc", (2, 9))):
        np.save(pred / f"{key}.npy", np.ones(shape, np.float32))
    return str(pred)


def _view(folder) -> subprocess.CompletedProcess:
    """A real process (a viewer that did start would serve until the timeout)."""
    return subprocess.run([sys.executable, os.path.join(ROOT, "infer.py"), "view", folder, "--port", "0"],
                          capture_output=True, text=True, timeout=120)


def test_view_on_a_truncated_npy_is_one_line(tmp_path):
    pytest.importorskip("viser")
    pred = _predictions(tmp_path)
    os.truncate(os.path.join(pred, "depth.npy"), 300)
    r = _view(os.path.dirname(pred))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{pred}/depth.npy: truncated: 300 bytes, its header ((2, 14, 14, 1) float32) needs" in r.stderr


def test_view_on_bad_json_in_frames_json_is_one_line(tmp_path, capsys):
    pytest.importorskip("viser")
    pred = _predictions(tmp_path)
    open(os.path.join(pred, "frames.json"), "w").write('{"frames": [')
    code = cli.main(["view", os.path.dirname(pred), "--port", "0"])  # refused before it serves
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and f"{pred}/frames.json: not a frames file (Expecting value" in err


@pytest.mark.parametrize("text,why", [('{"frames": [{"name": "a"}]}', "no 'source'"), ("[]", "frames file"),
                                      ('{"frames": [{"name": "a", "source": "a", "orig_hw": [1], "offset_xy": [0, 0],'
                                       ' "scale_xy": [1, 1]}]}', "a frame without two sizes")])
def test_read_frames_names_a_damaged_frames_json(tmp_path, text, why):
    from vggt3_jax.io.sink import read_frames

    (tmp_path / "frames.json").write_text(text)
    with pytest.raises(ValueError, match=rf"frames\.json: .*{why}"):
        read_frames(str(tmp_path))


def test_view_on_a_truncated_predictions_npz_is_one_line(tmp_path, capsys):
    pytest.importorskip("viser")
    pred = _predictions(tmp_path)
    rec = os.path.dirname(pred)
    np.savez(os.path.join(rec, "predictions.npz"), **{k[:-4]: np.load(os.path.join(pred, k))
                                                      for k in os.listdir(pred) if k.endswith(".npy")})
    shutil.move(os.path.join(pred, "frames.json"), os.path.join(rec, "frames.json"))
    shutil.rmtree(pred)
    os.truncate(os.path.join(rec, "predictions.npz"), 500)
    code = cli.main(["view", rec, "--port", "0"])  # refused before it serves
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and f"{rec}/predictions.npz: not a readable .npz archive" in err, err


def test_a_damaged_legacy_pt_is_named_when_torch_reads_it(tmp_path, capsys, monkeypatch):
    """With torch installed, torch.load's own errors on a cut legacy file (RuntimeError, EOFError, ...)
    are one line too (torch stands in here: it is not a dependency of the test environment)."""
    import types

    from util import fixture_path

    torch = types.ModuleType("torch")

    def load(path, **kw):
        raise RuntimeError("unexpected EOF, expected 3190 more bytes. The file might be corrupted.")

    torch.load = load
    monkeypatch.setitem(sys.modules, "torch", torch)
    raw = open(fixture_path("torch_legacy.pt"), "rb").read()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 2])
    line = _convert(capsys, tmp_path, tmp_path / "cut.pt")
    assert "cut.pt: not a readable legacy PyTorch checkpoint (RuntimeError: unexpected EOF" in line, line
