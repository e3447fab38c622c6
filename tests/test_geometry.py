"""Pose encoding <-> extrinsics/intrinsics round trips and unprojection against closed forms."""

import jax.numpy as jnp
import numpy as np

from vggt3_jax.ops.geometry import (
    closed_form_inverse_se3,
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    unproject_depth_map_to_point_map,
)

RNG = np.random.default_rng(1)


def _random_quats(n):
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_quat_to_mat_is_a_rotation_and_scale_free():
    q = _random_quats(64)
    r = np.asarray(quat_to_mat(jnp.asarray(q)))
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(quat_to_mat(jnp.asarray(3.7 * q))), r, atol=1e-5)  # unnormalised input
    # (x, y, z, w) = (0, 0, sin θ/2, cos θ/2) is a rotation by θ about z
    th = 0.7
    rz = np.asarray(quat_to_mat(jnp.asarray([0, 0, np.sin(th / 2), np.cos(th / 2)])))
    np.testing.assert_allclose(rz, [[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]],
                               atol=1e-6)


def test_mat_to_quat_inverts_quat_to_mat_with_nonnegative_w():
    q = _random_quats(256)
    q = np.concatenate([q, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])  # 180° edge cases
    back = np.asarray(mat_to_quat(quat_to_mat(jnp.asarray(q))))
    assert (back[:, 3] >= 0).all()
    np.testing.assert_allclose(np.abs(np.sum(back * q, -1)), 1.0, atol=1e-5)  # same rotation up to sign


def test_pose_encoding_round_trip_and_intrinsics():
    h, w = 42, 70
    q = _random_quats(8)
    q = q * np.sign(q[:, 3:])
    enc = np.concatenate([RNG.normal(size=(8, 3)), q, RNG.uniform(0.5, 2.0, size=(8, 2))], -1)
    extr, intr = pose_encoding_to_extri_intri(jnp.asarray(enc), (h, w))
    assert extr.shape == (8, 3, 4) and intr.shape == (8, 3, 3) and intr.dtype == jnp.float32
    intr = np.asarray(intr)
    np.testing.assert_allclose(intr[:, 0, 2], w / 2)  # principal point at the image centre
    np.testing.assert_allclose(intr[:, 1, 2], h / 2)
    np.testing.assert_allclose(intr[:, 1, 1], (h / 2) / np.tan(enc[:, 7] / 2), rtol=1e-5)  # fy from fov_h
    np.testing.assert_allclose(intr[:, 0, 0], (w / 2) / np.tan(enc[:, 8] / 2), rtol=1e-5)  # fx from fov_w
    back = np.asarray(extri_intri_to_pose_encoding(extr, jnp.asarray(intr), (h, w)))
    np.testing.assert_allclose(back, enc, atol=2e-5)


def test_closed_form_inverse_se3():
    q = _random_quats(5)
    rt = np.concatenate([np.asarray(quat_to_mat(jnp.asarray(q))), RNG.normal(size=(5, 3, 1))], -1)
    inv = np.asarray(closed_form_inverse_se3(jnp.asarray(rt)))
    full = np.concatenate([rt, np.broadcast_to([[[0, 0, 0, 1]]], (5, 1, 4))], 1)
    np.testing.assert_allclose(inv @ full, np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-5)


def test_unprojection_reprojects_to_integer_pixels():
    s, h, w = 2, 6, 9
    depth = RNG.uniform(1, 4, size=(s, h, w, 1))
    enc = np.concatenate([RNG.normal(size=(s, 3)), _random_quats(s), np.full((s, 2), 1.1)], -1)
    extr, intr = pose_encoding_to_extri_intri(jnp.asarray(enc), (h, w))
    pts = np.asarray(unproject_depth_map_to_point_map(jnp.asarray(depth), extr, intr))
    assert pts.shape == (s, h, w, 3)
    extr, intr = np.asarray(extr), np.asarray(intr)
    cam = np.einsum("sij,shwj->shwi", extr[:, :, :3], pts) + extr[:, None, None, :, 3]
    np.testing.assert_allclose(cam[..., 2], depth[..., 0], rtol=1e-5)
    pix = np.einsum("sij,shwj->shwi", intr, cam)
    u, v = pix[..., 0] / pix[..., 2], pix[..., 1] / pix[..., 2]
    np.testing.assert_allclose(u, np.broadcast_to(np.arange(w), (s, h, w)), atol=1e-4)  # no +0.5 offset
    np.testing.assert_allclose(v, np.broadcast_to(np.arange(h)[:, None], (s, h, w)), atol=1e-4)
