"""Where a call's per-view outputs go: the caller's sink, handed each minibatch as it leaves the device.

A sink has `put(key, start, block)` (views [start, start + n) of output `key` from a [b, n, ...] block),
`arrays()` (every output it holds, by key) and `scratch` (a folder where a streamed run may keep its
tokens between layers, or None for host memory) and `journal` (where a resumable run records its
progress, or None). `MemorySink` is the default; `io.sink.DiskSink`
writes `.npy` files for out-of-core runs. The runtime clips padded views before a sink sees them.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Sink(Protocol):
    scratch: str | None
    journal: object | None  # a resumable run's progress record (`io.journal.Journal`), or None

    def put(self, key: str, start: int, block) -> None: ...

    def arrays(self) -> dict: ...


class MemorySink:
    """Outputs in memory: a whole-call block is kept as it is (a device or sharded array stays one);
    minibatch blocks are concatenated over views when `arrays` is asked."""

    scratch = journal = None

    def __init__(self):
        self._blocks: dict[str, list] = {}

    def put(self, key: str, start: int, block) -> None:
        blocks = self._blocks.setdefault(key, [])
        have = sum(b.shape[1] for b in blocks)
        if start != have:
            raise ValueError(f"{key}: views must arrive in order; got views from {start}, expected {have}")
        blocks.append(block)

    def arrays(self) -> dict:
        return {k: v[0] if len(v) == 1 else np.concatenate([np.asarray(b) for b in v], axis=1)
                for k, v in self._blocks.items()}


class Clipped:
    """A sink seen through the real views only: views at or past `num_views` (padding) are dropped."""

    def __init__(self, sink, num_views: int):
        self.sink, self.num_views, self.scratch = sink, num_views, sink.scratch
        self.journal = getattr(sink, "journal", None)

    def put(self, key: str, start: int, block) -> None:
        n = min(block.shape[1], self.num_views - start)
        if n > 0:
            self.sink.put(key, start, block if n == block.shape[1] else block[:, :n])

    def arrays(self) -> dict:
        return self.sink.arrays()
