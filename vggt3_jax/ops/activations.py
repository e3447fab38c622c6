"""Output activations of the camera and DPT heads (official head_act.py semantics)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def base_act(x, kind: str):
    if kind == "linear":
        return x
    if kind == "relu":
        return jax.nn.relu(x)
    if kind == "exp":
        return jnp.exp(x)
    if kind == "inv_log":  # sign(x)·(exp(|x|) − 1)
        return jnp.sign(x) * jnp.expm1(jnp.abs(x))
    if kind == "expp1":
        return 1 + jnp.exp(x)
    if kind == "sigmoid":
        return jax.nn.sigmoid(x)
    raise ValueError(f"unknown activation {kind!r}")


def activate_pose(pose_enc, trans_act="linear", quat_act="linear", fl_act="relu"):
    """[t(3), quat(4), fov(2)] each through its activation (FoV: ReLU by default)."""
    t, q, fl = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7:]
    return jnp.concatenate([base_act(t, trans_act), base_act(q, quat_act), base_act(fl, fl_act)], axis=-1)


def activate_head(out_nhwc, activation: str, conf_activation: str):
    """Split [..., c] into (points/depth [..., c−1], confidence [...]) and activate each."""
    return base_act(out_nhwc[..., :-1], activation), base_act(out_nhwc[..., -1], conf_activation)
