"""The output sink: per-view outputs on disk as produced, opened lazily, host memory flat in N."""

import os
import sys

import cv2
import numpy as np
import pytest

import vggt3_jax
from vggt3_jax.cli import infer as cli
from vggt3_jax.data.preprocess import load_images, load_images_to
from vggt3_jax.io.store import DiskArray, PaddedViews, Spill
from vggt3_jax.reconstruction import Reconstruction

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "vggt3_jax", "demo", "example")


def test_disk_array_indexes_reads_and_writes_like_numpy(tmp_path):
    a = np.random.default_rng(0).random((7, 3, 4)).astype(np.float32)
    x = DiskArray.create(str(tmp_path / "a.npy"), a.shape, a.dtype)
    x.write(0, a[:3]), x.write(3, a[3:])
    assert np.array_equal(np.load(x.path), a) and len(x) == 7 and x.nbytes == a.nbytes
    for key in (2, -1, slice(1, 5), slice(None, None, -2), slice(5, 1, -1), (slice(2, 6), 0), (3, 1, 2),
                slice(9, 10), (Ellipsis, 0), [0, 2]):
        assert np.array_equal(x[key], a[key]), key
    assert np.array_equal(np.stack(list(x)), a) and np.array_equal(np.asarray(DiskArray(x.path)), a)
    with pytest.raises(ValueError, match="cannot write rows"):
        x.write(6, a[:2])
    with pytest.raises(IndexError):
        x[7]
    pv = PaddedViews(DiskArray.create(str(tmp_path / "i.npy"), (3, 3, 2, 2), np.float32), 5)
    pv.disk.write(0, np.ones((3, 3, 2, 2)))
    assert pv.shape == (1, 5, 3, 2, 2) and pv[:, 2:5].sum() == 12 and pv[:, 4:5].sum() == 0
    spill = Spill(str(tmp_path / "spill"))
    h = spill.put("t", a)
    assert isinstance(h, DiskArray) and np.array_equal(spill.get(h), a) and Spill(None).put("t", a) is a


def test_load_images_to_disk_equals_load_images(tmp_path):
    rng = np.random.default_rng(1)
    for i, (w, h) in enumerate([(160, 120), (120, 160), (140, 140)]):  # mixed sizes: padded as `stack` does
        cv2.imwrite(str(tmp_path / f"img{i}.png"), (rng.uniform(size=(h, w, 3)) * 255).astype(np.uint8))
    ref, ref_frames = load_images(str(tmp_path), size=70)
    disk, frames = load_images_to(str(tmp_path), str(tmp_path / "images.npy"), size=70)
    assert np.array_equal(np.asarray(disk), ref) and frames == ref_frames
    assert not os.path.exists(str(tmp_path / "images.npy.parts"))


@pytest.fixture(scope="module")
def demo():
    return vggt3_jax.load_model(os.path.join(ROOT, "vggt3_jax", "demo", "model"))


@pytest.mark.parametrize("chunk", [2, None], ids=["streamed", "in_memory"])
def test_out_of_core_equals_in_memory_and_saves_in_place(demo, tmp_path, chunk):
    files = [os.path.join(EXAMPLE, f) for f in sorted(os.listdir(EXAMPLE))[:5]]
    ref = vggt3_jax.reconstruct(demo, files, stream_chunk=chunk)
    out = tmp_path / "out"
    rec = vggt3_jax.reconstruct(demo, files, stream_chunk=chunk, output_dir=str(out))
    assert isinstance(rec.predictions["depth"], DiskArray) and rec.frames == ref.frames
    assert sorted(rec.predictions) == sorted(ref.predictions)
    for k, v in ref.predictions.items():  # the same compiled steps: equal, not close
        assert np.array_equal(np.asarray(rec.predictions[k]), v), k
    for a, b in zip(ref.points(max_points=500, with_index=True), rec.points(max_points=500, with_index=True)):
        assert np.array_equal(a, b)
    xyz, rgb, idx = ref.points(with_index=True)
    for views in ([3], [0, 2, 4], [4, 1, 2]):  # only those views, the percentile still of all views
        keep = np.isin(idx[:, 0], views)
        for a, b in zip((xyz[keep], rgb[keep], idx[keep]), rec.points(with_index=True, views=views)):
            assert np.array_equal(a, b)
    with pytest.raises(ValueError, match=r"views must be indices in \[0, 5\)"):
        rec.points(views=[5])
    assert not os.path.exists(out / "predictions" / ".scratch")
    summary = rec.save(str(out))  # completes its own folder
    assert summary["points"] == ref.save(str(tmp_path / "mem"))["points"]
    for name in ("points.ply", "scene.glb", "cameras.json", "transforms.json", "scene.npz", "sparse", "depth"):
        assert os.path.exists(out / name), name
    reopened = Reconstruction.open(str(out))
    assert isinstance(reopened.predictions["depth"], DiskArray) and reopened.frames == ref.frames
    assert np.array_equal(reopened.depth, ref.depth) and reopened.scene.num_views == 5
    mem = Reconstruction.open(str(tmp_path / "mem"))  # the npz layout reopens too, in memory
    assert np.array_equal(mem.depth, ref.depth) and mem.frames == ref.frames
    reopened.save(str(tmp_path / "copy"))  # elsewhere: predictions/ linked or copied
    assert np.array_equal(np.load(tmp_path / "copy" / "predictions" / "depth.npy"), ref.predictions["depth"])


def test_out_of_core_refuses_a_full_folder_and_non_finite_outputs(demo, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("user data")
    with pytest.raises(Exception, match="not empty"):
        vggt3_jax.reconstruct(demo, EXAMPLE, output_dir=str(tmp_path / "full"))
    assert (tmp_path / "full" / "keep.txt").read_text() == "user data"
    bad = np.full((2, 3, 70, 70), 0.5, np.float32)
    broken = vggt3_jax.load_model(os.path.join(ROOT, "vggt3_jax", "demo", "model"))
    import jax

    broken.state = jax.tree.map(lambda a: a * np.nan, broken.state)
    with pytest.raises(ValueError, match="not finite"):
        vggt3_jax.reconstruct(broken, bad, stream_chunk=1, output_dir=str(tmp_path / "nan"))
    assert sorted(os.listdir(tmp_path)) == ["full"]  # no half-written folder


def test_cli_out_of_core(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main([EXAMPLE, "--checkpoint", "demo", "--out-of-core", "--stream-chunk", "4",
                     "--output", str(out)]) == 0
    cap = capsys.readouterr()
    assert "reconstructed 8 views" in cap.out
    assert "streaming 2 minibatches: " in cap.err and "dense heads: " in cap.err  # progress bars
    assert sorted(os.listdir(out / "predictions"))[:2] == ["depth.npy", "depth_conf.npy"]
    assert Reconstruction.open(str(out)).predictions["images"].shape == (8, 3, 70, 70)
    assert cli.main([EXAMPLE, "--checkpoint", "demo", "--out-of-core", "--ba", "--output", str(tmp_path / "b")]) == 2
    assert "--out-of-core keeps the views on disk" in capsys.readouterr().err and not (tmp_path / "b").exists()


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status (Linux)")
def test_host_memory_stays_flat_in_the_number_of_views():
    """Measured in fresh processes (benchmarks/host_memory.py): the peak host memory a streamed
    out-of-core run adds for 160 views is within a quarter of the outputs' growth from 16 views."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from host_memory import measure

    small, big = (measure(n, "sink", size=70, chunk=4) for n in (16, 160))
    assert big["outputs"] > 9 * small["outputs"]
    assert big["growth"] - small["growth"] < 0.25 * (big["outputs"] - small["outputs"]), (small, big)
