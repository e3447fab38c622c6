"""The VGGT track head against the official code (vggt_track_tiny fixture), its inputs and its errors."""

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file
from util import assemble_weights, compare_all, fixture_path, rel_err

import vggt3_jax
from vggt3_jax import runtime

TOL64 = 1e-8  # the fixture README's float64 criterion (every array, both cases)
ISLAND_42x70 = 5e-7  # DINO's pos-embed interpolation runs in float32 in the official code (vggt_tiny README)


def _case(name):
    with np.load(fixture_path("vggt_track_tiny", f"track_{name}.npz")) as z:
        return dict(z)


@pytest.fixture(scope="module")
def track_weights(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("w") / "vggt_track_tiny.safetensors")
    sd = load_file(assemble_weights("vggt_tiny", path))
    sd.update(load_file(fixture_path("vggt_track_tiny", "track_weights.safetensors")))
    save_file(sd, path)
    return path


def _outputs(preds, extras):
    out = {"track": preds["track"], "vis": preds["vis"], "conf": preds["conf"],
           "track_list": np.stack([np.asarray(t) for t in preds["track_list"]]),
           "feature_maps": np.asarray(extras["track_feature_maps"]).transpose(0, 1, 4, 2, 3)}  # NCHW as official
    return out


def test_track_head_parity_float64(track_weights, x64):
    """Through the public loader and runtime: every fixture array within 1e-8·max|ref|."""
    model = vggt3_jax.load_model(track_weights, dtype="float64", progress=False)
    assert model.config.name == "tiny_track"  # the checkpoint's keys pick the preset with a track head
    ref = _case("s3_70x70")
    preds, extras = runtime.run(model, "predict", ref["images"], query_points=ref["query_points"], internals=True)
    errs = compare_all(_outputs(preds, extras), ref, TOL64, inputs=("images", "query_points"))
    assert max(errs.values()) < 1e-13  # in practice the port reproduces the official code to round-off
    direct = model(ref["images"][0], query_points=ref["query_points"][0])  # [S,3,H,W] and [N,2]
    np.testing.assert_array_equal(np.asarray(direct["track"]), np.asarray(preds["track"]))


def test_tracker_parity_float64_both_cases(track_weights, x64):
    """The tracker alone on the official feature maps: 1e-8 on both cases, incl. the odd 21×35 map."""
    import jax.numpy as jnp

    tracker = vggt3_jax.load_model(track_weights, dtype="float64", progress=False).module.track_head.tracker
    for name in ("s3_70x70", "s3_42x70"):
        ref = _case(name)
        fmaps = jnp.asarray(ref["feature_maps"].transpose(0, 1, 3, 4, 2))
        track_list, vis, conf = tracker(jnp.asarray(ref["query_points"]), fmaps, 4)
        got = {"track": track_list[-1], "vis": vis, "conf": conf, "track_list": np.stack(track_list)}
        compare_all(got, ref, TOL64, inputs=("images", "query_points", "feature_maps"))


def test_track_head_42x70_feature_maps(track_weights, x64):
    """The odd-size case through the whole model: its feature maps carry the official float32 island of
    DINO's pos-embed interpolation (≤ 1.6e-7), which the refinement loop then amplifies, so only the
    feature maps are held to a bound here; the tracker itself is exact on them (test above)."""
    model = vggt3_jax.load_model(track_weights, dtype="float64", progress=False)
    ref = _case("s3_42x70")
    preds, extras = runtime.run(model, "predict", ref["images"], query_points=ref["query_points"], internals=True)
    assert rel_err(_outputs(preds, extras)["feature_maps"], ref["feature_maps"]) <= ISLAND_42x70
    assert preds["track"].shape == (1, 3, 5, 2) and np.isfinite(np.asarray(preds["track"])).all()
    np.testing.assert_allclose(np.asarray(preds["track"])[:, 0], ref["query_points"], atol=1e-12)


def test_track_head_float32_smoke(track_weights):
    model = vggt3_jax.load_model(track_weights, progress=False)
    ref = _case("s3_70x70")
    preds = model(ref["images"].astype(np.float32), query_points=ref["query_points"])
    assert rel_err(preds["track"], ref["track"]) <= 2e-2  # float32 cannot show parity (fixture README)
    assert len(preds["track_list"]) == 4 and preds["vis"].shape == preds["conf"].shape == (1, 3, 8)


def test_padded_views_do_not_move_tracks(track_weights, x64):
    """A masked (padded) view is invisible to the real views' tracks: the time attention masks it."""
    model = vggt3_jax.load_model(track_weights, dtype="float64", progress=False)
    ref = _case("s3_70x70")
    images = np.concatenate([ref["images"], ref["images"][:, :1] * 0.5], axis=1)  # a 4th view, masked
    mask = np.array([[1, 1, 1, 0]], np.float32)
    preds = model(images, query_points=ref["query_points"], view_mask=mask)
    for k in ("track", "vis", "conf"):
        assert rel_err(np.asarray(preds[k])[:, :3], ref[k]) <= TOL64, k


def test_query_point_errors(track_weights):
    model = vggt3_jax.load_model(track_weights, progress=False)
    images = _case("s3_70x70")["images"].astype(np.float32)
    with pytest.raises(ValueError, match=r"query_points must be \[N, 2\] or \[B=1, N, 2\]"):
        model(images, query_points=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="must lie in the 70×70 model image"):
        model(images, query_points=np.array([[10.0, 80.0]]))
    with pytest.raises(ValueError, match="finite"):
        model(images, query_points=np.array([[np.nan, 1.0]]))


def test_models_without_a_track_head_say_so(vggt_tiny_model):
    images = _case("s3_70x70")["images"].astype(np.float32)
    with pytest.raises(ValueError, match="has no track head.*VGG-T³ checkpoints have none"):
        vggt_tiny_model(images, query_points=np.array([[10.0, 10.0]]))


def test_linearized_models_have_no_track_head():
    from vggt3_jax.config import ttt_config

    assert ttt_config(vggt3_jax.preset("vggt_1b")).track_head is None
    assert vggt3_jax.preset("vggt3_1b").track_head is None and vggt3_jax.preset("vggt_1b").track_head is not None


def test_model_tracker_puts_each_query_view_first(track_weights):
    """Bundle adjustment's tracker: view q's points tracked by the model run with view q first, returned
    in input order; the query view's own track is its query points."""
    from vggt3_jax.reconstruction.ba import tracks

    model = vggt3_jax.load_model(track_weights, progress=False)
    images = _case("s3_70x70")["images"][0].astype(np.float32)
    xy = _case("s3_70x70")["query_points"][0]  # 8 points: the float32 smoke test's compiled shape
    track, vis = tracks.model_tracker(model, images)(2, xy)
    ref = model(images[[2, 0, 1]], query_points=xy)
    np.testing.assert_array_equal(track[[2, 0, 1]], np.asarray(ref["track"])[0])
    np.testing.assert_array_equal(vis[[2, 0, 1]], np.asarray(ref["vis"])[0])
    np.testing.assert_allclose(track[2], xy, atol=1e-4)


@pytest.mark.slow
def test_refine_with_a_track_model_uses_its_tracks(track_weights):
    """rec.refine(model) with a model that has a track head: its tracks are the correspondences (random
    weights track nothing the geometry confirms, so the predicted cameras are kept, and say so)."""
    model = vggt3_jax.load_model(track_weights, progress=False)
    rec = vggt3_jax.reconstruct(model, _case("s3_70x70")["images"][0].astype(np.float32))
    out = rec.refine(model)
    assert out.refine_report.source == "track head"
    assert out.refine_report.refined == [] or "(track head)" in "\n".join(out.refine_report.lines())
