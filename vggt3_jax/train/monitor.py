"""What a training run reports: metrics.jsonl, TensorBoard event files, held-out evaluation, and the
loss curve.

Every record is one JSON line with its `step` (training lines: the loss terms, lr, images/s; eval
lines: `eval/<scene or mean>/<protocol>.<metric>`), and, with TensorBoard on, the same scalars in
event files under `WORKDIR/tensorboard/` (tensorboardX, the `tensorboard` extra) plus, per held-out
scene, its predicted depth as an image (`eval/depth/<scene>`). Held-out scenes are scored with
`eval.py`'s protocols (`vggt3_jax.eval.protocols.evaluate`) on the current weights. A finished run
draws `WORKDIR/loss_curve.png` from metrics.jsonl (`eval.plots`; skipped without matplotlib).
"""

from __future__ import annotations

import json
import os

import numpy as np

from vggt3_jax.data.scenes import load_scene
from vggt3_jax.eval import plots
from vggt3_jax.eval.protocols import evaluate

LOSS_CURVE = "loss_curve.png"


def flat(d: dict, prefix: str = "") -> dict:
    """Nested metrics -> {"a.b": value} with numbers only."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = float(v)
    return out


class Monitor:
    """Append-only metrics (JSONL, and TensorBoard when asked) written by the lead process only."""

    def __init__(self, workdir: str, tensorboard: bool = False, lead: bool = True):
        self.lead, self.writer = lead, None
        self.path = os.path.join(workdir, "metrics.jsonl")
        self._log = open(self.path, "a") if lead else None
        if tensorboard and lead:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                raise ImportError("TensorBoard logging needs tensorboardX: pip install 'vggt3-jax[tensorboard]'") \
                    from None
            self.writer = SummaryWriter(os.path.join(workdir, "tensorboard"))

    def write(self, step: int, scalars: dict, prefix: str = "") -> None:
        if not self.lead:
            return
        rec = {f"{prefix}{k}": v for k, v in scalars.items()}
        self._log.write(json.dumps({**rec, "step": step}) + "\n")
        self._log.flush()
        if self.writer is not None:
            for k, v in rec.items():
                self.writer.add_scalar(k if prefix else f"train/{k}", v, step)
            self.writer.flush()

    def write_eval(self, step: int, result: dict) -> None:
        """A held-out evaluation: its numbers as `write(prefix="eval/")`; its images ([H, W, 3] uint8,
        `HeldOut`'s depth strips) to TensorBoard only (metrics.jsonl stays numbers)."""
        images = {k: v for k, v in result.items() if isinstance(v, np.ndarray) and v.ndim == 3}
        self.write(step, {k: v for k, v in result.items() if k not in images}, prefix="eval/")
        self.images(step, images, prefix="eval/")

    def images(self, step: int, images: dict, prefix: str = "") -> None:
        if not self.lead or self.writer is None or not images:
            return
        for k, v in images.items():
            self.writer.add_image(f"{prefix}{k}", v, step, dataformats="HWC")
        self.writer.flush()

    def plot_losses(self) -> None:
        """WORKDIR/loss_curve.png from metrics.jsonl (lead process; skipped, warned once, without matplotlib)."""
        if self.lead:
            plots.write_loss_curve(self.path, os.path.join(os.path.dirname(self.path), LOSS_CURVE))

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
        if self.writer is not None:
            self.writer.close()


class HeldOut:
    """evaluate(model) -> {"<scene>/...": value, "mean/...": value} over held-out scene folders."""

    def __init__(self, folders: list[str], views: int | None = None, ttt_steps: int = 2):
        if not folders:
            raise ValueError("no held-out scenes to evaluate")
        self.scenes = {os.path.basename(os.path.normpath(f)): load_scene(f) for f in folders}
        self.views, self.ttt_steps = views, ttt_steps

    def __call__(self, model) -> dict:
        """Also "depth/<scene>": image | ground-truth | predicted depth of a few views (`Monitor.write_eval`
        sends these to TensorBoard)."""
        per, strips = {}, {}
        for name, sc in self.scenes.items():
            scores, shown = evaluate(model, sc, num_views=self.views, ttt_steps=self.ttt_steps, localization=False,
                                     return_predictions=True)
            per[name], strips[f"depth/{name}"] = flat(scores), _strip(shown)
        keys = sorted({k for r in per.values() for k in r})
        mean = {k: float(np.mean([r[k] for r in per.values() if k in r])) for k in keys}
        out = {f"mean/{k}": v for k, v in mean.items()}
        if len(per) > 1:
            out.update({f"{name}/{k}": v for name, r in per.items() for k, v in r.items()})
        return {**out, **strips}


def _strip(shown: dict) -> np.ndarray:
    scene = shown["scene"]
    return plots.depth_strips(scene.images, shown["depth"], scene.depth, None if scene.depth is None else scene.valid)
