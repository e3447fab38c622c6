"""Training-view augmentation: shapes on the patch grid, crops whose intrinsics follow the pixels exactly,
and batches that honour the view range, the adaptive batch and the mesh multiples."""

import numpy as np
import pytest

from vggt3_jax.data.scenes import write_scene
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.train.augment import crop_box, crop_resize, sample_shape
from vggt3_jax.train.data import Batches


def test_shapes_sit_on_the_patch_grid_with_the_long_side_fixed():
    rng = np.random.default_rng(0)
    shapes = {sample_shape(rng, 518, (0.5, 2.0), 14) for _ in range(400)}
    assert all(h % 14 == 0 and w % 14 == 0 and max(h, w) == 518 for h, w in shapes)
    ratios = [w / h for h, w in shapes]
    assert max(ratios) > 1.8 and min(ratios) < 0.55  # both orientations, to the ends of the range
    assert sample_shape(rng, 70, (1.0, 1.0), 14) == (70, 70)
    with pytest.raises(ValueError, match="multiple of the patch"):
        sample_shape(rng, 500, (0.5, 2.0), 14)
    with pytest.raises(ValueError, match="aspect range"):
        sample_shape(rng, 518, (2.0, 0.5), 14)


@pytest.mark.parametrize("hw_out", [(56, 98), (98, 42), (28, 28), (140, 84)])
def test_intrinsics_follow_the_warped_pixels(hw_out):
    """Warp a coordinate image (channel = source pixel u, v): every output pixel's ray under the new K
    must be the ray of the source pixel it shows, under the old K (bilinear/area reproduce linear maps)."""
    h, w = 70, 84
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    coords = np.stack([u, v, np.zeros_like(u)], -1)
    K = np.array([[60.0, 0, 41.3], [0, 62.0, 35.2], [0, 0, 1]])
    depth = np.ones((h, w), np.float32)
    box = crop_box((h, w), hw_out, np.random.default_rng(3), scale=0.9)
    img, dep, val, K2 = crop_resize(coords, depth, np.ones((h, w), bool), K, hw_out, box)
    assert img.shape == (*hw_out, 3) and dep.shape == hw_out and val.shape == hw_out and val.all()
    vv, uu = np.mgrid[0:hw_out[0], 0:hw_out[1]]
    inner = (slice(2, -2), slice(2, -2))  # the border pixels sample past the source edge
    ray_out = np.linalg.solve(K2, np.stack([uu, vv, np.ones_like(uu)]).reshape(3, -1)).reshape(3, *hw_out)
    src = np.stack([img[..., 0], img[..., 1], np.ones(hw_out)]).reshape(3, -1)
    ray_src = np.linalg.solve(K, src).reshape(3, *hw_out)
    # bilinear reproduces a linear map to cv2's 1/32-px weight grid; INTER_AREA at a non-integer factor
    # weighs unevenly (±0.04 px); a half-pixel convention slip would be 0.5 px
    tol_px = 0.05 if hw_out[1] < box[3] else 2e-3
    np.testing.assert_allclose(ray_out[:, inner[0], inner[1]], ray_src[:, inner[0], inner[1]], atol=tol_px / K[0, 0])


def test_depth_and_validity_are_resampled_nearest():
    rng = np.random.default_rng(0)
    depth = rng.choice([1.0, 2.0, 3.0], size=(70, 70)).astype(np.float32)
    valid = rng.random((70, 70)) > 0.3
    _, dep, val, _ = crop_resize(np.zeros((70, 70, 3), np.float32), depth, valid, np.eye(3), (42, 56),
                                 crop_box((70, 70), (42, 56), rng))
    assert set(np.unique(dep)) <= {0.0, 1.0, 2.0, 3.0}  # no blended depths across edges
    assert val.any() and (dep[val] > 0).all()


@pytest.fixture(scope="module")
def scene_dirs(tmp_path_factory):
    d = tmp_path_factory.mktemp("aug_scenes")
    return [write_scene(str(d / f"s{i}"), make_scene(i, 10, (42, 56))) for i in range(2)]


def test_batches_honour_view_range_adaptive_batch_and_multiples(scene_dirs):
    data = Batches(scene_dirs, 2, seed=1, max_views=8, images_per_step=16, long_side=56, aspect_range=(0.5, 2.0),
                   multiples=(2, 2))
    seen = set()
    for step in range(12):
        b = data(step)
        n, s, c, h, w = b["images"].shape
        assert 2 <= s <= 8 and s % 2 == 0 and n % 2 == 0 and n == max(2, 16 // s // 2 * 2)
        assert max(h, w) == 56 and h % 14 == 0 and w % 14 == 0
        assert b["depth"].shape == (n, s, h, w) and b["intrinsic"].shape == (n, s, 3, 3)
        seen.add((s, h, w))
        for k, v in data(step).items():  # a pure function of the step: what exact resume relies on
            np.testing.assert_array_equal(v, b[k])
    assert len({s for s, _, _ in seen}) > 1 and len({(h, w) for _, h, w in seen}) > 1
    assert data.nominal_images == 16


def test_batches_reject_mixed_sizes_without_a_long_side(scene_dirs, tmp_path):
    other = write_scene(str(tmp_path / "o"), make_scene(5, 4, (28, 28)))
    with pytest.raises(ValueError, match="differ in image size"):
        Batches(scene_dirs + [other], 4)
    Batches(scene_dirs + [other], 4, long_side=28)  # resized to one shape: fine


def test_crop_boxes_stay_inside_for_every_shape():
    rng = np.random.default_rng(0)
    for hw_in in [(28, 28), (70, 70), (37, 91), (480, 640)]:
        for _ in range(200):
            hw_out = sample_shape(rng, 56, (0.5, 2.0), 14)
            y0, x0, ch, cw = crop_box(hw_in, hw_out, rng)
            assert 0 <= y0 and y0 + ch <= hw_in[0] + 1e-9 and 0 <= x0 and x0 + cw <= hw_in[1] + 1e-9
            assert cw / ch == pytest.approx(hw_out[1] / hw_out[0], rel=1e-6)
