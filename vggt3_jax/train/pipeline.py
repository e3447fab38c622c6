"""The training input pipeline on grain: one element per step, holding this process's share of it.

Element `step` of `StepSource` is the (collections × views) block of step's global batch that this
process's devices hold on the (data, views) mesh (`Batches.block`), so a process reads and decodes
only its own share of every batch. `pipeline()` reads elements in order on `threads` threads and, with
`workers`, in that many worker processes (grain's mp_prefetch, spawned); the order is the steps'
order whatever the counts, and each element is a pure function of (seed, step). The iterator's state
goes into the training checkpoint (grain's orbax handler: one file per process), so a resumed run
continues the iterator where it stopped instead of recomputing its position.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
import sys
import threading
import time

import grain
import numpy as np
from absl import flags

from vggt3_jax.train.data import Batches

UNBOUNDED = 2**40  # the source's length: runs are bounded by their step count, not by the data


@dataclasses.dataclass(frozen=True)
class Share:
    """The block of the mesh this process's devices form: rows [r0, r1) of `data`'s R, cols of `views`' C."""

    rows: tuple[int, int, int] = (0, 1, 1)
    cols: tuple[int, int, int] = (0, 1, 1)

    @classmethod
    def of(cls, mesh) -> Share:
        """This process's share of `mesh` (the whole batch without one); refused unless it is one rectangle."""
        if mesh is None:
            return cls()
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        dv = (mesh.shape["data"], mesh.shape["views"])
        held = NamedSharding(mesh, P("data", "views")).addressable_devices_indices_map(dv).values()
        cells = {(i[0].indices(dv[0])[0], i[1].indices(dv[1])[0]) for i in held}
        rows, cols = sorted({r for r, _ in cells}), sorted({c for _, c in cells})
        if cells != {(r, c) for r in rows for c in cols} or rows != list(range(rows[0], rows[-1] + 1)) \
                or cols != list(range(cols[0], cols[-1] + 1)):
            raise ValueError("this process's devices do not hold one rectangular block of the (data, views) "
                             "mesh; order the mesh's devices by process")
        return cls((rows[0], rows[-1] + 1, dv[0]), (cols[0], cols[-1] + 1, dv[1]))

    def block(self, b: int, s: int) -> tuple[slice, slice]:
        """(collections, views) of a [b, s] batch this share holds (b, s multiples of the mesh's sizes)."""
        (r0, r1, rn), (c0, c1, cn) = self.rows, self.cols
        return slice(b * r0 // rn, b * r1 // rn), slice(s * c0 // cn, s * c1 // cn)

    @property
    def whole(self) -> bool:
        return self.rows[1] - self.rows[0] == self.rows[2] and self.cols[1] - self.cols[0] == self.cols[2]


class StepSource:
    """grain's random-access source protocol over steps: [step] -> this share's block of step's batch,
    with `_step` and `_global` = (b, s) of the whole batch."""

    def __init__(self, batches: Batches, share: Share):
        self.batches, self.share = batches, share

    def __len__(self) -> int:
        return UNBOUNDED

    def __getitem__(self, step: int) -> dict:
        step = int(step)
        b, s, _ = self.batches.plan(np.random.default_rng([self.batches.seed, step]))
        out = self.batches.block(step, *self.share.block(b, s))
        return dict(out, _step=np.int64(step), _global=np.array([b, s]))

    def __repr__(self) -> str:
        return f"StepSource({len(self.batches.scenes)} scenes, share {self.share})"


def pipeline(batches: Batches, share: Share, start: int, stop: int | None = None, *, workers: int = 0,
             threads: int = 2, buffer: int = 2, worker_init_fn=None) -> grain.IterDataset:
    """Steps start, start+1, ..., stop−1 of `batches` (this share's blocks) as a grain IterDataset;
    nothing past `stop` is read ahead."""
    if workers < 0 or threads < 0 or buffer < 1:
        raise ValueError(f"need workers >= 0, threads >= 0, buffer >= 1; got {workers}, {threads}, {buffer}")
    if not flags.FLAGS.is_parsed():  # grain reads absl flags; a program without absl has not parsed them
        flags.FLAGS.mark_as_parsed()
    ds = grain.MapDataset.source(StepSource(batches, share))[start:stop]
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=threads, prefetch_buffer_size=buffer if threads else 0))
    if workers:
        _start_resource_tracker()
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=buffer),
                            worker_init_fn=functools.partial(_init_worker, os.getpid(), worker_init_fn))
    return it


def _start_resource_tracker():
    """The tracker the workers' shared memory registers with, started without its leak warning: workers
    stopped mid-run (Ctrl-C, an error) hold batches they had not handed over; the tracker unlinks those
    (nothing is left behind) but printed a warning for them on the user's terminal after the one line."""
    from multiprocessing import resource_tracker

    option = "ignore:resource_tracker:UserWarning"  # -W for the tracker's interpreter only
    sys.warnoptions.append(option)
    try:
        resource_tracker.ensure_running()
    finally:
        sys.warnoptions.remove(option)


def _init_worker(parent: int, then, index: int, count: int):
    """In each worker process: leave Ctrl-C to the training process (which closes the workers; each
    would print its own traceback), exit when that process is gone (a killed run's workers would
    otherwise wait forever on their full queues), then the caller's own init."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    if then is not None:
        then(index, count)
