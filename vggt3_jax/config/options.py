"""Per-call execution options: typed records, one default each (architecture lives in config/schema.py).

`ExecOptions` is how a call runs, built and validated once where the call enters (the Python API or
the command line) and passed down whole. `RunOptions` is the part a traced forward needs; it is
hashable, so jitted calls take it as a static argument. `MixArgs` is what a global mixer receives for
one block: a pytree whose arrays (token mask, frozen fast weights) trace and whose options stay static.
"""

from __future__ import annotations

import dataclasses

import jax
from jax.sharding import Mesh

from vggt3_jax.parallel import Layout

INFER_TTT_STEPS = 2  # inner TTT steps at inference: the official setting
TRAIN_TTT_STEPS = 1  # inner TTT steps in training: the official recipe
TTT_STEP_CHOICES = ("1", "2", "auto")  # what the command lines accept
FRAMES_CHUNK = 8  # views per DPT-head chunk (memory only)
MESH_AXES = {"data", "views"}
HOST_OFFLOAD = ("auto", "pinned_host", "numpy")  # where streamed tokens wait between passes


def check_steps(ttt_steps) -> None:
    if ttt_steps != "auto" and (isinstance(ttt_steps, bool) or not isinstance(ttt_steps, int) or ttt_steps < 0):
        raise ValueError(f"ttt_steps must be a non-negative int or 'auto', got {ttt_steps!r}")


def resolve_steps(ttt_steps, num_views: int) -> int:
    """1 | 2 | "auto" (= 2 + N//1000, the official heuristic for N views)."""
    check_steps(ttt_steps)
    return 2 + num_views // 1000 if ttt_steps == "auto" else ttt_steps


def _positive_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 1


@dataclasses.dataclass(frozen=True)
class ExecOptions:
    """How one call runs: every execution choice in one frozen record, each value checked here.

    ttt_steps: inner TTT steps, a non-negative int or "auto" (2 + N//1000). frames_chunk: views per
    DPT-head chunk. mesh: a (data, views) mesh to shard the views over (`vggt3_jax.make_mesh`).
    stream_chunk: None (in memory), views per device per streamed step, or "auto" (the largest that
    fits `memory_budget` bytes, default the device's free memory). host_offload: where streamed tokens
    wait between passes ("auto" | "pinned_host" | "numpy"). progress: tqdm bars over the streamed layers
    and minibatches (off by default: quiet in notebooks and tests; the command lines turn it on).
    """

    ttt_steps: int | str = INFER_TTT_STEPS
    frames_chunk: int = FRAMES_CHUNK
    mesh: Mesh | None = None
    stream_chunk: int | str | None = None
    host_offload: str = "auto"
    memory_budget: int | None = None
    progress: bool = False

    def __post_init__(self):
        check_steps(self.ttt_steps)
        if not _positive_int(self.frames_chunk):
            raise ValueError(f"frames_chunk must be a positive number of views, got {self.frames_chunk!r}")
        if self.mesh is not None and not (isinstance(self.mesh, Mesh) and set(self.mesh.axis_names) == MESH_AXES):
            raise ValueError(f"mesh must be a (data, views) jax Mesh (vggt3_jax.make_mesh), got {self.mesh!r}")
        if self.stream_chunk not in (None, "auto") and not _positive_int(self.stream_chunk):
            raise ValueError(f"stream_chunk must be a positive number of views per device or 'auto', got "
                             f"{self.stream_chunk!r}")
        if self.host_offload not in HOST_OFFLOAD:
            raise ValueError(f"host_offload must be one of {HOST_OFFLOAD}, got {self.host_offload!r}")
        if self.memory_budget is not None and not _positive_int(self.memory_budget):
            raise ValueError(f"memory_budget must be a positive number of bytes, got {self.memory_budget!r}")
        if not isinstance(self.progress, bool):
            raise ValueError(f"progress must be True or False, got {self.progress!r}")

    @classmethod
    def build(cls, options: ExecOptions | None = None, **kw) -> ExecOptions:
        """`options` (default: the defaults) with the keyword arguments given in place, checked: what every
        API entry calls with its caller's keywords."""
        unknown = set(kw) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise TypeError(f"unknown execution options {sorted(unknown)}; see vggt3_jax.ExecOptions")
        base = options if options is not None else cls()
        if not isinstance(base, ExecOptions):
            raise TypeError(f"options must be a vggt3_jax.ExecOptions, got {type(base).__name__}")
        return dataclasses.replace(base, **kw) if kw else base

    def check_model(self, is_ttt: bool, model_name: str, mixer: str) -> None:
        """The rules that depend on the model, the same for every model kind and value."""
        if self.stream_chunk is not None and not is_ttt:
            raise ValueError(f"stream_chunk needs a TTT model: {model_name!r}'s {mixer!r} global mixer attends "
                             "over all views at once and cannot stream; run it in memory or sharded (mesh=)")

    def replace(self, **kw) -> ExecOptions:
        return dataclasses.replace(self, **kw)


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How to run the network (not what it is): inner steps, head chunking, remat, sharding layout."""

    ttt_steps: int = INFER_TTT_STEPS
    frames_chunk: int = FRAMES_CHUNK
    remat: str | None = None  # a jax.checkpoint_policies name applied per block (training)
    layout: Layout | None = None  # set by the runtime on a mesh; None runs on one device
    internals: bool = False  # also return the kept aggregator layers (tests, localization parity)
    # the platforms the program is built for (an export; ops/target.py); None: the backend it runs on
    platforms: tuple[str, ...] | None = None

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
