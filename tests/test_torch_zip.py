"""The zip `.pt` reader on crafted files: every record that would read outside its storage is refused
with one ValueError naming the tensor, a record cannot be rewritten after its checks, a storage is read
only as far as its tensors reach (a decompression bomb costs nothing), and a storage shorter than the
archive claims is refused (built here with pickle + zipfile, no torch needed)."""

import collections
import pickle
import struct
import sys
import tracemalloc
import types
import zipfile

import numpy as np
import pytest

from vggt3_jax.checkpoints.readers import read_state_dict


class _StorageRef:
    pass


def _craft(path, monkeypatch, *, offset=0, shape=(2, 3), stride=(3, 1), numel=6, nbytes=None, state=None,
           second_type=None, compress=zipfile.ZIP_STORED, key="w"):
    """A torch-zip state dict {key: float32 tensor} whose record says offset/shape/stride/numel (state:
    a pickle BUILD state for the record; second_type: a second tensor on the same storage, declared as
    that storage type)."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*a):  # only referenced by name in the pickle
        raise AssertionError

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch.FloatStorage = type("FloatStorage", (), {"__module__": "torch"})
    torch.IntStorage = type("IntStorage", (), {"__module__": "torch"})
    torch._utils = utils
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "torch._utils", utils)

    class Tensor:
        def __init__(self, storage=None):
            self.storage = storage or _StorageRef()

        def __reduce__(self):
            args = (self.storage, offset, shape, stride, False, collections.OrderedDict())
            return (_rebuild_tensor_v2, args) if state is None else (_rebuild_tensor_v2, args, state)

    class Typed(_StorageRef):
        pass

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            if not isinstance(obj, _StorageRef):
                return None
            kind = getattr(torch, second_type) if isinstance(obj, Typed) else torch.FloatStorage
            return ("storage", kind, "0", "cpu", numel)

    import io

    buf = io.BytesIO()
    tensors = collections.OrderedDict([(key, Tensor())])
    if second_type:
        tensors["v"] = Tensor(Typed())
    Pickler(buf, protocol=2).dump(tensors)
    data = np.arange(numel, dtype=np.float32).tobytes() if nbytes is None else b"\0" * nbytes
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", buf.getvalue())
        z.writestr("archive/byteorder", "little")
        z.writestr("archive/data/0", data, compress_type=compress)
    monkeypatch.delitem(sys.modules, "torch")
    monkeypatch.delitem(sys.modules, "torch._utils")
    return str(path)


def test_a_well_formed_crafted_file_reads_back(tmp_path, monkeypatch):
    sd = read_state_dict(_craft(tmp_path / "ok.pt", monkeypatch, offset=1, shape=(2, 2), stride=(1, 2)))
    np.testing.assert_array_equal(sd.get("w"), np.array([[1, 3], [2, 4]], np.float32))


@pytest.mark.parametrize("record,match", [
    (dict(offset=-1_000_000), "negative offset"),
    (dict(offset=10**10), "reaches element"),
    (dict(offset=6, shape=(1,), stride=(1,)), "reaches element 6 of a storage of 6"),  # the storage's end
    (dict(shape=(2, 3), stride=(10**12, 1)), "reaches element"),  # would segfault as_strided
    (dict(stride=(-3, 1)), "negative"),
    (dict(shape=(-2, 3)), "negative"),
    (dict(numel=6, nbytes=20), "holds 20 bytes, not the 6 elements"),
    (dict(shape=(2, 3), stride=(3,)), "malformed record"),
])
def test_crafted_records_are_refused_naming_the_tensor(tmp_path, monkeypatch, record, match):
    path = _craft(tmp_path / "bad.pt", monkeypatch, **record)
    with pytest.raises(ValueError, match=rf"bad\.pt: tensor 'w': .*{match}"):
        read_state_dict(path)


def _claim_size(path, member: str, size: int):
    """Rewrite `member`'s sizes in the local header and the central directory: the archive now claims
    `size` bytes for a member that holds fewer (what a cut-short download or a crafted file looks like)."""
    raw = bytearray(open(path, "rb").read())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member)
    local = info.header_offset
    struct.pack_into("<II", raw, local + 18, size, size)  # compressed, uncompressed size
    central = raw.rfind(b"PK\x01\x02" + raw[local + 4:local + 6])  # the last central entry is this member's
    for at in range(len(raw) - 46, 0, -1):
        if raw[at:at + 4] == b"PK\x01\x02" and raw[at + 46:at + 46 + len(member)] == member.encode():
            central = at
            break
    struct.pack_into("<II", raw, central + 20, size, size)
    open(path, "wb").write(bytes(raw))


def test_a_storage_shorter_than_the_archive_claims_is_refused(tmp_path, monkeypatch):
    """16 bytes on disk, 24 claimed: reading the claimed size would take bytes of the next header (or
    past the buffer, as the unchecked reader did); it is one ValueError naming the file."""
    path = _craft(tmp_path / "cut.pt", monkeypatch, numel=6, nbytes=16)
    _claim_size(path, "archive/data/0", 24)
    with pytest.raises(ValueError, match=r"cut\.pt: .*(cannot be read|truncated)"):
        read_state_dict(path).get("w")


def test_a_record_cannot_be_rewritten_after_it_is_built(tmp_path, monkeypatch):
    """A pickle BUILD state that would change a checked record's dtype (or storage, offset) is refused."""
    path = _craft(tmp_path / "build.pt", monkeypatch, state={"dtype": "bfloat16", "offset": 10**9})
    with pytest.raises(ValueError, match=r"build\.pt: not a readable PyTorch state dict .*extra state"):
        read_state_dict(path)


def test_one_storage_declared_as_two_types_is_refused(tmp_path, monkeypatch):
    path = _craft(tmp_path / "types.pt", monkeypatch, second_type="IntStorage")  # float32 and int32: same size
    with pytest.raises(ValueError, match=r"types\.pt: .*storage 0 is declared twice"):
        read_state_dict(path)


def test_a_tensor_name_that_is_not_a_string_is_refused(tmp_path, monkeypatch):
    path = _craft(tmp_path / "int.pt", monkeypatch, key=7)
    with pytest.raises(ValueError, match=r"int\.pt: tensor names must be strings, got 7"):
        read_state_dict(path)


def test_a_decompression_bomb_is_read_only_as_far_as_its_tensor_reaches(tmp_path, monkeypatch):
    """A 64 MiB storage of zeros deflates to ~64 KiB; its one tensor uses 6 elements: loading it holds a
    few KiB, not 64 MiB (the unbounded reader decompressed all of it)."""
    numel = 16 * 2**20
    path = _craft(tmp_path / "bomb.pt", monkeypatch, numel=numel, nbytes=4 * numel, compress=zipfile.ZIP_DEFLATED)
    assert (tmp_path / "bomb.pt").stat().st_size < 2**20
    tracemalloc.start()
    try:
        w = read_state_dict(path).get("w")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(w, np.zeros((2, 3), np.float32))
    assert peak < 4 * 2**20, f"{peak / 2**20:.1f} MiB held while reading 24 bytes of a 64 MiB storage"


@pytest.mark.parametrize("seed", range(40))
def test_a_damaged_archive_is_refused_or_read_never_a_crash(tmp_path, monkeypatch, seed):
    """Random byte flips and a truncation of a valid file: a ValueError naming it, or a correct read."""
    path = _craft(tmp_path / "ok.pt", monkeypatch, offset=1, shape=(2, 2), stride=(1, 2))
    raw = bytearray(open(path, "rb").read())
    rng = np.random.default_rng(seed)
    for at in rng.integers(0, len(raw), size=int(rng.integers(1, 4))):
        raw[at] ^= int(rng.integers(1, 256))
    if seed % 4 == 0:
        raw = raw[:int(rng.integers(1, len(raw)))]
    bad = tmp_path / "damaged.pt"
    bad.write_bytes(bytes(raw))
    try:
        w = read_state_dict(str(bad)).get("w")
    except ValueError as e:
        assert "damaged.pt" in str(e), e
    else:
        assert w.shape == (2, 2) and w.dtype == np.float32


_READ_W = """
import sys
from vggt3_jax.checkpoints.readers import read_state_dict
w = read_state_dict(sys.argv[1]).get("w")
peak = [int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0] / 1024
print(w.shape, w.sum(), peak)
"""


@pytest.mark.slow
def test_the_issues_768_mib_bomb_peaks_small_in_a_process_of_its_own(tmp_path, monkeypatch):
    """The issue's case: a small .pt (< 1 MB here) whose deflated storage inflates to 768 MiB, one tensor
    using 6 elements of it (the unbounded reader peaked at 1.83 GB); the peak is measured in a process of
    its own."""
    import subprocess

    numel = 768 * 2**20 // 4
    small = _craft(tmp_path / "records.pt", monkeypatch, numel=numel, nbytes=0)  # the records, 0-byte storage
    path = str(tmp_path / "bomb.pt")
    with zipfile.ZipFile(small) as src, zipfile.ZipFile(path, "w") as z:
        for name in ("archive/data.pkl", "archive/byteorder"):
            z.writestr(name, src.read(name))
        info = zipfile.ZipInfo("archive/data/0")
        info.compress_type = zipfile.ZIP_DEFLATED
        with z.open(info, "w", force_zip64=True) as f:
            for _ in range(768):  # a MiB at a time: never 768 MiB in this process
                f.write(bytes(2**20))
    assert (tmp_path / "bomb.pt").stat().st_size < 2**20
    r = subprocess.run([sys.executable, "-c", _READ_W, path], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    shape, total, peak = r.stdout.rsplit(" ", 2)
    assert shape == "(2, 3)" and float(total) == 0.0 and float(peak) < 200, r.stdout
