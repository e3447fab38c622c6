"""The training run: initialisation, orbax checkpoints (async, last K kept), exact resume, metrics JSONL."""

from __future__ import annotations

import json
import math
import os
import time

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from .. import parallel, runtime
from ..atomic import atomic_file
from ..checkpoints.load import load_model
from ..model import Model, build_model
from .data import Batches, prefetch
from .step import TrainConfig, make_step, optimizer, split


class NonFiniteLoss(RuntimeError):
    pass


def init_model(init: str, config, seed: int = 0, mixer: str = "ttt") -> Model:
    """`scratch`, `vggt:PATH` (linearise a VGGT checkpoint into VGG-T³) or `vggt3:PATH` (continue).

    From scratch the global mixer is `mixer` (ttt, or a softmax variant for the VGGT baseline).
    """
    from ..config import MixerConfig, resolve_config
    from ..linearization import linearize, ttt_config

    if init == "scratch":
        cfg = resolve_config(config)
        if mixer == "ttt":
            return build_model(cfg if cfg.mixer.kind == "ttt" else ttt_config(cfg), seed=seed)
        if cfg.mixer.kind == "ttt":
            raise ValueError(f"--mixer {mixer} needs a VGGT config, not the TTT config {cfg.name!r}")
        return build_model(cfg.replace(mixer=MixerConfig(kind=mixer)), seed=seed)
    kind, _, path = init.partition(":")
    if kind == "vggt":
        return linearize(path, config, seed=seed)
    if kind == "vggt3":
        return load_model(path, config, progress=False)
    raise ValueError(f"--init {init!r}: expected scratch, vggt:PATH or vggt3:PATH")


class Trainer:
    def __init__(self, model: Model, data: Batches, workdir: str, cfg: TrainConfig, save_every: int = 100,
                 keep: int = 3, mesh=None):
        self.model, self.data, self.cfg, self.workdir = model, data, cfg, os.path.abspath(workdir)
        self.save_every = save_every  # 0: no checkpoints
        self.graphdef, self.train, self.frozen, self.rest = split(model.module, cfg.trainable)
        self.mesh = mesh
        need = parallel.mesh_multiples(mesh)
        if any(m % n for m, n in zip(data.multiples, need)):
            raise ValueError(f"batches must come in multiples of the mesh's (data, views) = {need}; "
                             f"build Batches(..., multiples={need})")
        if mesh is not None:  # parameters replicated over the mesh; batches sharded in `_put`
            self.train, self.frozen, self.rest = (parallel.replicate(t, mesh) for t in
                                                  (self.train, self.frozen, self.rest))
        self.tx = optimizer(cfg, data.nominal_images)
        self.opt_state = self.tx.init(self.train)
        if mesh is not None:  # as the step returns it: otherwise the second step compiles the program again
            self.opt_state = parallel.replicate(self.opt_state, mesh)
        self.step_fn = make_step(self.graphdef, self.tx, cfg, mesh)
        self.step = 0
        # Synchronous saves on CPU meshes (fake devices in tests), asynchronous on GPU/TPU. The CI hang
        # first blamed on async saves was the test process exhausting vm.max_map_count (tests/conftest.py).
        async_save = not (mesh is not None and jax.default_backend() == "cpu")
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=max(save_every, 1),
                                            enable_async_checkpointing=async_save)
        self.ckpt = ocp.CheckpointManager(os.path.join(self.workdir, "checkpoints"), options=opts)
        self.metrics_path = os.path.join(self.workdir, "metrics.jsonl")

    def _state(self):
        return {"train": self.train, "opt_state": self.opt_state}

    def restore(self, step: int | None = None) -> bool:
        """Resume from the latest (or a given) checkpoint: parameters, optimizer state, step; data follows."""
        latest = self.ckpt.latest_step() if step is None else step
        if latest is None:
            return False
        # restored where the live state is (replicated over the mesh), so the next step reuses the program
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding),
                                self._state())
        got = self.ckpt.restore(latest, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                                meta=ocp.args.JsonRestore()))
        self.train, self.opt_state = got.state["train"], got.state["opt_state"]
        self.step = int(got.meta["step"])
        if os.path.isfile(self.metrics_path):  # drop log lines of steps after the checkpoint (a killed run)
            with open(self.metrics_path) as f:
                lines = [ln for ln in f if ln.strip() and json.loads(ln)["step"] <= self.step]
            with atomic_file(self.metrics_path) as f:
                f.writelines(lines)
        return True

    def save(self, force: bool = False):
        if not self.save_every:
            return
        self.ckpt.save(self.step, args=ocp.args.Composite(state=ocp.args.StandardSave(self._state()),
                                                          meta=ocp.args.JsonSave({"step": self.step})), force=force)

    def run(self, steps: int, progress: bool = True, log_every: int = 1) -> list[dict]:
        from tqdm import tqdm

        os.makedirs(self.workdir, exist_ok=True)
        history = []
        t0 = time.time()
        lead = jax.process_index() == 0  # one process writes the log and draws the bar
        bar = tqdm(total=steps, initial=self.step, desc="training", disable=not (progress and lead))
        with open(self.metrics_path, "a") if lead else open(os.devnull, "w") as log:
            for step, batch in prefetch(self.data, self.step, steps):
                with runtime.mesh_scope(self.mesh):
                    self.train, self.opt_state, m = self.step_fn(self.train, self.opt_state, self.frozen, self.rest,
                                                                 self._put(batch))
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                bad = [k for k, v in m.items() if not math.isfinite(v)]
                if bad:
                    raise NonFiniteLoss(f"step {step}: non-finite {', '.join(bad)} (total {m['total']})")
                self.step = step + 1
                b, s = batch["images"].shape[:2]
                m.update(step=self.step, lr=float(self.tx_lr(step)), images=b * s, views=s,
                         images_per_s=b * s / max(time.time() - t0, 1e-9))
                t0 = time.time()
                history.append(m)
                if self.step % log_every == 0:
                    log.write(json.dumps(m) + "\n")
                    log.flush()
                self.save()
                bar.update(1)
                bar.set_postfix(loss=f"{m['total']:.4f}")
        if self.save_every and self.ckpt.latest_step() != self.step:
            self.save(force=True)
        self.ckpt.wait_until_finished()
        bar.close()
        return history

    def _put(self, batch: dict) -> dict:
        if self.mesh is None:
            return jax.device_put(batch)
        spec = NamedSharding(self.mesh, P("data", "views"))
        return {k: parallel.global_array(v, spec) for k, v in batch.items()}

    def tx_lr(self, step: int) -> float:
        from .step import schedule

        return schedule(self.cfg, self.data.nominal_images)(step)

    def export(self, path: str):
        """The trained model as a saved model (`load_model(path)`)."""
        module = nnx.merge(self.graphdef, self.train, self.frozen, self.rest)
        return Model(module).save(path, overwrite=True)

    def close(self):
        self.ckpt.wait_until_finished()
        self.ckpt.close()


def param_digest(tree) -> float:
    return float(sum(np.abs(np.asarray(x, np.float64)).sum() for x in jax.tree.leaves(tree)))
