"""Per-call execution options: one typed record, one default each (architecture lives in config.py).

`RunOptions` is what a forward needs beyond images and weights; it is hashable, so jitted calls take
it as a static argument. `MixArgs` is what a global mixer receives for one block: a pytree whose
arrays (token mask, frozen fast weights) trace and whose options stay static.
"""

from __future__ import annotations

import dataclasses

import jax

from vggt3_jax.parallel import Layout

INFER_TTT_STEPS = 2  # inner TTT steps at inference: the official setting
TRAIN_TTT_STEPS = 1  # inner TTT steps in training: the official recipe
TTT_STEP_CHOICES = ("1", "2", "auto")  # what the command lines accept
FRAMES_CHUNK = 8  # views per DPT-head chunk (memory only)


def resolve_steps(ttt_steps, num_views: int) -> int:
    """1 | 2 | "auto" (= 2 + N//1000, the official heuristic for N views)."""
    if ttt_steps == "auto":
        return 2 + num_views // 1000
    if isinstance(ttt_steps, bool) or not isinstance(ttt_steps, int) or ttt_steps < 0:
        raise ValueError(f"ttt_steps must be a non-negative int or 'auto', got {ttt_steps!r}")
    return ttt_steps


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How to run the network (not what it is): inner steps, head chunking, remat, sharding layout."""

    ttt_steps: int = INFER_TTT_STEPS
    frames_chunk: int = FRAMES_CHUNK
    remat: str | None = None  # a jax.checkpoint_policies name applied per block (training)
    layout: Layout | None = None  # set by the runtime on a mesh; None runs on one device
    internals: bool = False  # also return the kept aggregator layers (tests, localization parity)

    def replace(self, **kw) -> RunOptions:
        return dataclasses.replace(self, **kw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MixArgs:
    """The per-block input of a global mixer besides its tokens and positions."""

    token_mask: jax.Array | None = None  # [b, n] 1 real, 0 padding
    fast_weights: object = None  # frozen FastWeights (localization queries), else fitted here
    grid: tuple = dataclasses.field(default=(), metadata=dict(static=True))  # (s, h, w, patch_start)
    opts: RunOptions = dataclasses.field(default=RunOptions(), metadata=dict(static=True))
