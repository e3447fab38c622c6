"""Pictures, as PNG bytes: per scene of `eval.py run` the predicted against the ground-truth camera
trajectory and a depth grid; for `train.py` the loss curve (from metrics.jsonl) and depth strips for
TensorBoard.

matplotlib (the bench / notebook / test extras, not a main dependency) is imported only when a picture
is drawn, on an Agg canvas of its own (pyplot's global backend, a notebook's included, is left alone);
without it the pictures are skipped with one warning. The TensorBoard strips need numpy only.
"""

from __future__ import annotations

import io
import json
import os
import warnings

import numpy as np

from vggt3_jax.eval import metrics
from vggt3_jax.io.atomic import atomic_file

DEPTH_VIEWS = 4  # views in a depth grid or strip, evenly spaced over the scene
LOSS_TERMS = ("camera", "depth_reg", "depth_grad", "depth_conf", "point_reg", "point_grad", "point_conf")  # losses.py
EVAL_CURVES = ("poses.ate", "depth.abs_rel", "pointmap.chamfer")  # held-out means in the loss-curve picture
_WARNED: list = []  # the one "no matplotlib" warning of this process
# viridis at 0, 1/4, 1/2, 3/4, 1: the depth colours of the TensorBoard strips, without matplotlib
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float32)


def _figure(width: float, height: float):
    """A matplotlib Figure on its own Agg canvas, or None (warned once) without matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        if not _WARNED:
            _WARNED.append(True)
            warnings.warn("matplotlib is not installed: the pictures are skipped (pip install matplotlib)",
                          stacklevel=3)
        return None
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def write_png(path: str, data: bytes) -> None:
    with atomic_file(path, "wb") as f:
        f.write(data)


def _unit(depth_unit: str) -> str:
    return "scene units" if depth_unit == "scene" else depth_unit


def shown_views(n: int, k: int = DEPTH_VIEWS) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(int))


def view_axes(centres: np.ndarray) -> np.ndarray:
    """Principal axes [3, 3] (rows, widest spread first) of camera centres: a scene's world frame has no
    agreed 'up', so the top view is the plane the cameras spread in most and the side view shows the
    widest axis against the narrowest."""
    centred = centres - centres.mean(0)
    if not np.any(centred):
        return np.eye(3)
    return np.linalg.svd(centred, full_matrices=True)[2]


def _paths(ax, g: np.ndarray, p: np.ndarray) -> None:
    seg = np.stack([g, p, np.full_like(g, np.nan)], 1).reshape(-1, 2)  # one line per view, NaN-separated
    ax.plot(*seg.T, color="0.6", lw=0.7, label="error (same view)")
    ax.plot(*g.T, "-o", color="tab:blue", ms=3, lw=1.6, label="ground truth")
    ax.plot(*p.T, "-o", color="tab:orange", ms=3, lw=1.2, label="predicted (Sim(3)-aligned)")
    ax.plot(*g[0], marker="*", ms=13, color="black", ls="none", label="first view")


def trajectory_png(pred_ext, gt_ext, depth_unit: str = "m", title: str = "") -> bytes | None:
    """Camera centres, ground truth and predicted after the Sim(3) alignment ATE scores
    (`metrics.aligned_centres`), in a top and a side view; None without matplotlib."""
    fig = _figure(11, 5)
    if fig is None:
        return None
    pred, gt = metrics.aligned_centres(np.asarray(pred_ext, np.float64), np.asarray(gt_ext, np.float64))
    axes, mu = view_axes(gt), gt.mean(0)
    p, g = (pred - mu) @ axes.T, (gt - mu) @ axes.T
    ate = float(np.sqrt(np.mean(np.sum((pred - gt) ** 2, -1))))
    unit = _unit(depth_unit)
    for k, (a, b, name) in enumerate(((0, 1, "top view"), (0, 2, "side view"))):
        ax = fig.add_subplot(1, 2, k + 1)
        _paths(ax, g[:, [a, b]], p[:, [a, b]])
        ax.set_title(name)
        ax.set_xlabel(f"principal axis {a + 1} ({unit})")
        ax.set_ylabel(f"principal axis {b + 1} ({unit})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{title}: camera centres of {len(gt)} views, ATE {ate:.3g} {unit}".lstrip(": "))
    return _png(fig)


def _depth_range(depth: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    v = depth[valid & np.isfinite(depth)]
    if not v.size:
        return 0.0, 1.0
    lo, hi = np.percentile(v, [2, 98])
    return float(lo), float(max(hi, lo + 1e-6))


def depth_grid_png(images, gt_depth, pred_depth, valid, depth_unit: str = "m", title: str = "",
                   names=None) -> bytes | None:
    """A row per shown view: the image, the ground-truth depth and the predicted depth times the one
    median scale the depth metric uses (`metrics.median_scale`), in one colour range; None without
    matplotlib. images [S, h, w, 3] in [0, 1], depth [S, h, w], valid [S, h, w]."""
    idx = shown_views(len(images))
    fig = _figure(9.5, 2.4 * len(idx) + 0.7)
    if fig is None:
        return None
    scale = float(metrics.median_scale(pred_depth, gt_depth, valid))
    lo, hi = _depth_range(gt_depth[idx], valid[idx])
    unit = _unit(depth_unit)
    cols = ("image", "ground-truth depth", f"predicted depth × {scale:.3g}")
    for r, i in enumerate(idx):
        row = [fig.add_subplot(len(idx), 3, 3 * r + c + 1) for c in range(3)]
        row[0].imshow(np.clip(images[i], 0.0, 1.0))
        row[1].imshow(np.where(valid[i], gt_depth[i], np.nan), cmap="viridis", vmin=lo, vmax=hi)
        shown = row[2].imshow(pred_depth[i] * scale, cmap="viridis", vmin=lo, vmax=hi)
        for c, ax in enumerate(row):
            ax.set(xticks=[], yticks=[])
            if r == 0:
                ax.set_title(cols[c], fontsize=10)
        row[0].set_ylabel(str(names[i]) if names is not None else f"view {i}", fontsize=8)
        fig.colorbar(shown, ax=row[1:], label=f"depth ({unit})", shrink=0.9)
    fig.suptitle(f"{title}: depth (white: no ground truth)".lstrip(": "))
    return _png(fig)


def scene_pictures(name: str, shown: dict) -> dict[str, bytes]:
    """{file name: PNG} for one scored scene (the second value of `protocols.evaluate(...,
    return_predictions=True)`): its trajectory and, with ground-truth depth, its depth grid; {} without
    matplotlib."""
    scene = shown["scene"]
    traj = trajectory_png(shown["extrinsic"], scene.extrinsic, scene.depth_unit, name)
    if traj is None:
        return {}
    out = {f"{name}_trajectory.png": traj}
    if scene.depth is not None:
        out[f"{name}_depth.png"] = depth_grid_png(scene.images, scene.depth, shown["depth"], scene.valid,
                                                  scene.depth_unit, name, scene.names)
    return out


def read_metrics(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _smoothed(y: np.ndarray) -> np.ndarray:
    """A centred running mean over ~1/20 of the run (the raw per-step loss is noisy)."""
    k = max(1, len(y) // 20) | 1
    if k == 1:
        return y
    padded = np.pad(y, k // 2, mode="edge")
    return np.convolve(padded, np.ones(k) / k, mode="valid")


def loss_curve_png(records: list[dict]) -> bytes | None:
    """Total loss, its terms and (when the run evaluated held-out scenes) their mean scores against the
    step, from metrics.jsonl records; None without training records or matplotlib."""
    train = [r for r in records if "total" in r]
    evals = [r for r in records if any(f"eval/mean/{k}" in r for k in EVAL_CURVES)]
    if not train:
        return None
    fig = _figure(5.5 * (3 if evals else 2), 4.2)
    if fig is None:
        return None
    steps = np.array([r["step"] for r in train])
    ax = fig.add_subplot(1, 3 if evals else 2, 1)
    total = np.array([r["total"] for r in train], np.float64)
    ax.plot(steps, total, color="tab:blue", alpha=0.35, lw=0.8, label="per step")
    ax.plot(steps, _smoothed(total), color="tab:blue", lw=1.8, label="running mean")
    ax.set(title="total loss", xlabel="step", ylabel="loss")
    ax = fig.add_subplot(1, 3 if evals else 2, 2)
    for term in LOSS_TERMS:
        if any(term in r for r in train):
            got = [(r["step"], r[term]) for r in train if term in r]
            ax.plot(*np.array(got).T, lw=1.0, label=term)
    ax.set(title="loss terms", xlabel="step", ylabel="loss")
    if evals:
        ax = fig.add_subplot(1, 3, 3)
        for key in EVAL_CURVES:
            got = [(r["step"], r[f"eval/mean/{key}"]) for r in evals if f"eval/mean/{key}" in r]
            if got:
                ax.plot(*np.array(got).T, "-o", ms=3, label=key)
        ax.set(title="held-out scenes (mean)", xlabel="step", ylabel="score")
    for ax in fig.axes:
        ax.grid(alpha=0.3)
        ax.xaxis.get_major_locator().set_params(integer=True)  # steps
        if ax.get_legend_handles_labels()[0]:  # a run logging no terms has none to name
            ax.legend(fontsize=8)
    return _png(fig)


def write_loss_curve(metrics_path: str, out_path: str) -> bool:
    """metrics.jsonl -> the loss-curve PNG at out_path (atomically); False when there was nothing to draw."""
    png = loss_curve_png(read_metrics(metrics_path)) if os.path.isfile(metrics_path) else None
    if png is None:
        return False
    write_png(out_path, png)
    return True


def colourise(depth: np.ndarray, lo: float, hi: float, valid: np.ndarray | None = None) -> np.ndarray:
    """Depth [h, w] -> viridis RGB uint8 [h, w, 3] over [lo, hi]; invalid pixels black."""
    t = np.clip((np.nan_to_num(depth, nan=lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(t.astype(int), len(_VIRIDIS) - 2)
    f = (t - i)[..., None]
    rgb = _VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f
    if valid is not None:
        rgb[~valid] = 0
    return np.round(rgb).astype(np.uint8)


def depth_strips(images, pred_depth, gt_depth=None, valid=None) -> np.ndarray:
    """[rows·h, cols·w, 3] uint8 for TensorBoard: a row per shown view, the image, the ground-truth depth
    (if any) and the predicted depth (times the median scale to the ground truth), in one colour range."""
    idx = shown_views(len(images))
    if gt_depth is not None:
        valid = (gt_depth > 0) if valid is None else valid
        scale = float(metrics.median_scale(pred_depth, gt_depth, valid))
        lo, hi = _depth_range(gt_depth[idx], valid[idx])
    else:
        scale = 1.0
        lo, hi = _depth_range(pred_depth[idx], np.ones(pred_depth[idx].shape, bool))
    rows = []
    for i in idx:
        row = [np.round(np.clip(images[i], 0.0, 1.0) * 255).astype(np.uint8)]
        if gt_depth is not None:
            row.append(colourise(gt_depth[i], lo, hi, valid[i]))
        row.append(colourise(pred_depth[i] * scale, lo, hi))
        rows.append(np.concatenate(row, 1))
    return np.concatenate(rows, 0)
