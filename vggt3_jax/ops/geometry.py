"""Camera geometry: pose encoding absT_quaR_FoV <-> extrinsics/intrinsics, unprojection.

Conventions (official VGGT): extrinsics are camera-from-world [R|t] in OpenCV axes; quaternions are
scalar-last (x, y, z, w); the principal point is the image centre; pixel coordinates are integers
u = 0..W−1 with no half-pixel offset.
"""

from __future__ import annotations

import jax.numpy as jnp


def quat_to_mat(q_xyzw):
    """Rotation matrices [..., 3, 3] from (possibly unnormalised) quaternions [..., 4] (x, y, z, w)."""
    i, j, k, r = (q_xyzw[..., n] for n in range(4))
    s = 2.0 / jnp.sum(q_xyzw * q_xyzw, axis=-1)
    m = [1 - s * (j * j + k * k), s * (i * j - k * r), s * (i * k + j * r),
         s * (i * j + k * r), 1 - s * (i * i + k * k), s * (j * k - i * r),
         s * (i * k - j * r), s * (j * k + i * r), 1 - s * (i * i + j * j)]
    return jnp.stack(m, axis=-1).reshape(*q_xyzw.shape[:-1], 3, 3)


def mat_to_quat(rot):
    """Quaternions [..., 4] (x, y, z, w), w ≥ 0, from rotation matrices [..., 3, 3].

    The PyTorch3D construction the official code uses: the best-conditioned of four candidates.
    """
    m = [[rot[..., a, b] for b in range(3)] for a in range(3)]
    m00, m11, m22 = m[0][0], m[1][1], m[2][2]
    q_abs = jnp.sqrt(jnp.maximum(0.0, jnp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                                                 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)))
    # candidate c is (w, x, y, z) scaled by 2·q_abs[c]
    cands = jnp.stack([
        jnp.stack([q_abs[..., 0] ** 2, m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]], -1),
        jnp.stack([m[2][1] - m[1][2], q_abs[..., 1] ** 2, m[1][0] + m[0][1], m[0][2] + m[2][0]], -1),
        jnp.stack([m[0][2] - m[2][0], m[1][0] + m[0][1], q_abs[..., 2] ** 2, m[2][1] + m[1][2]], -1),
        jnp.stack([m[1][0] - m[0][1], m[2][0] + m[0][2], m[2][1] + m[1][2], q_abs[..., 3] ** 2], -1),
    ], axis=-2)
    cands = cands / (2.0 * jnp.maximum(q_abs[..., None], 0.1))
    best = jnp.argmax(q_abs, axis=-1)
    wxyz = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    wxyz = jnp.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return jnp.concatenate([wxyz[..., 1:], wxyz[..., :1]], axis=-1)


def pose_encoding_to_extri_intri(pose_enc, image_size_hw: tuple[int, int]):
    """pose_enc [..., 9] = [t(3), quat xyzw(4), fov_h, fov_w] -> (extrinsic [..., 3, 4], intrinsic [..., 3, 3]).

    Intrinsics are float32 as in the official code; fy comes from fov_h and H, fx from fov_w and W.
    """
    h, w = image_size_hw
    t, q = pose_enc[..., :3], pose_enc[..., 3:7]
    fov_h, fov_w = pose_enc[..., 7], pose_enc[..., 8]
    extrinsic = jnp.concatenate([quat_to_mat(q), t[..., None]], axis=-1)
    fy = (h / 2.0) / jnp.tan(fov_h / 2.0)
    fx = (w / 2.0) / jnp.tan(fov_w / 2.0)
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    intrinsic = jnp.stack([fx, zero, zero + w / 2.0, zero, fy, zero + h / 2.0, zero, zero, one], -1)
    return extrinsic, intrinsic.reshape(*fx.shape, 3, 3).astype(jnp.float32)


def extri_intri_to_pose_encoding(extrinsic, intrinsic, image_size_hw: tuple[int, int]):
    """The inverse of `pose_encoding_to_extri_intri` (ground truth for training); float32."""
    h, w = image_size_hw
    quat = mat_to_quat(extrinsic[..., :3, :3])
    fov_h = 2 * jnp.arctan((h / 2.0) / intrinsic[..., 1, 1])
    fov_w = 2 * jnp.arctan((w / 2.0) / intrinsic[..., 0, 0])
    enc = jnp.concatenate([extrinsic[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], axis=-1)
    return enc.astype(jnp.float32)


def closed_form_inverse_se3(se3):
    """Inverse of [..., 3|4, 4] rigid transforms as [..., 4, 4]: [Rᵀ | −Rᵀt]."""
    rot, t = se3[..., :3, :3], se3[..., :3, 3:]
    rt = jnp.swapaxes(rot, -1, -2)
    top = jnp.concatenate([rt, -rt @ t], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], se3.dtype), (*se3.shape[:-2], 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def depth_to_cam_points(depth_hw, intrinsic):
    """Camera-frame points [..., h, w, 3] from z-depth [..., h, w]; integer pixel coordinates."""
    h, w = depth_hw.shape[-2:]
    u = jnp.arange(w, dtype=depth_hw.dtype)[None, :]
    v = jnp.arange(h, dtype=depth_hw.dtype)[:, None]
    fx, fy = intrinsic[..., 0, 0, None, None], intrinsic[..., 1, 1, None, None]
    cx, cy = intrinsic[..., 0, 2, None, None], intrinsic[..., 1, 2, None, None]
    x = (u - cx) * depth_hw / fx
    y = (v - cy) * depth_hw / fy
    return jnp.stack([x, y, depth_hw], axis=-1)


def unproject_depth_map_to_point_map(depth, extrinsic, intrinsic):
    """World points [..., h, w, 3] from depth [..., h, w] or [..., h, w, 1] and camera-from-world extrinsics.

    Mirrors the official utility, which rounds camera coordinates to float32 before the rigid transform.
    """
    if depth.shape[-1] == 1:
        depth = depth[..., 0]
    cam = depth_to_cam_points(depth, intrinsic).astype(jnp.float32)
    c2w = closed_form_inverse_se3(extrinsic)
    rot, t = c2w[..., None, None, :3, :3], c2w[..., None, None, :3, 3]
    return jnp.einsum("...ij,...j->...i", rot, cam.astype(rot.dtype)) + t


def with_geometry(preds: dict) -> dict:
    """`preds` plus extrinsic, intrinsic and world_points_from_depth, computed as the official utilities do."""
    hw = preds["depth"].shape[-3:-1] if "depth" in preds else preds["images"].shape[-2:]
    extrinsic, intrinsic = pose_encoding_to_extri_intri(preds["pose_enc"], hw)
    out = dict(preds, extrinsic=extrinsic, intrinsic=intrinsic)
    if "depth" in preds:
        out["world_points_from_depth"] = unproject_depth_map_to_point_map(preds["depth"], extrinsic, intrinsic)
    return out
