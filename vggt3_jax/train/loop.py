"""The training run: initialisation, orbax checkpoints (async, last K kept) holding the parameters,
the optimizer state and the input pipeline's iterator state (`pipeline.py`), exact resume, metrics
(JSONL, optional TensorBoard) and held-out evaluation every `eval_every` steps (`monitor.py`)."""

from __future__ import annotations

import gc
import json
import math
import os
import time
import warnings

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from jax.sharding import NamedSharding, SingleDeviceSharding
from jax.sharding import PartitionSpec as P

from vggt3_jax import parallel, runtime
from vggt3_jax.checkpoints.linearization import linearize, ttt_config
from vggt3_jax.checkpoints.load import load_model
from vggt3_jax.config import MixerConfig, resolve_config
from vggt3_jax.io.atomic import atomic_file, raise_if_interrupted
from vggt3_jax.model import Model, build_model
from vggt3_jax.train.data import Batches
from vggt3_jax.train.monitor import Monitor
from vggt3_jax.train.pipeline import Share, pipeline
from vggt3_jax.train.step import TrainConfig, schedule, shared_step, split


class NonFiniteLoss(RuntimeError):
    pass


class DamagedCheckpoint(ValueError):
    """No checkpoint step of a run could be restored (each named with what failed)."""


class _Unreadable(Exception):
    """Checkpoint `step` could not be restored: its item folder `path` and the innermost error."""

    def __init__(self, step: int, path: str, error: BaseException):
        while error.__cause__ is not None or error.__context__ is not None:  # the innermost says most
            error = error.__cause__ or error.__context__
        text = (str(error).strip().splitlines() or [""])[0].split(" [tensorstore_spec")[0]
        self.step = step
        super().__init__(f"{path}: damaged checkpoint step {step} ({type(error).__name__}: {text[:300]})")


def _free_name(path: str) -> str:
    """`path`, or path-2, path-3, ... if taken (a step damaged twice keeps both)."""
    out, k = path, 1
    while os.path.exists(out):
        k += 1
        out = f"{path}-{k}"
    return out


def init_model(init: str, config, seed: int = 0, mixer: str = "ttt") -> Model:
    """`scratch`, `vggt:PATH` (linearise a VGGT checkpoint into VGG-T³) or `vggt3:PATH` (continue).

    From scratch the global mixer is `mixer` (ttt, or a softmax variant for the VGGT baseline).
    """

    if init == "scratch":
        cfg = resolve_config(config)
        if mixer == "ttt":
            return build_model(cfg if cfg.is_ttt else ttt_config(cfg), seed=seed)
        if cfg.is_ttt:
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
                 keep: int = 3, mesh=None, evaluate=None, eval_every: int = 0, tensorboard: bool = False,
                 workers: int = 0, threads: int = 2):
        self.model, self.data, self.cfg, self.workdir = model, data, cfg, os.path.abspath(workdir)
        self._schedule = schedule(cfg, data.nominal_images)  # lr per step, evaluated on the host
        self.workers, self.threads = workers, threads  # the input pipeline's processes and threads
        self.share = Share.of(mesh)  # the block of every batch this process reads
        self._it, self._it_start = None, None  # the pipeline's iterator and the step it began at
        self.save_every = save_every  # 0: no checkpoints
        self.evaluate, self.eval_every, self.tensorboard = evaluate, eval_every, tensorboard  # evaluate(Model) -> dict
        self.graphdef, self.train, self.frozen, self.rest = split(model.module, cfg.trainable)
        self.mesh = mesh
        need = parallel.mesh_multiples(mesh)
        if any(m % n for m, n in zip(data.multiples, need)):
            raise ValueError(f"batches must come in multiples of the mesh's (data, views) = {need}; "
                             f"build Batches(..., multiples={need})")
        # Every input of the step placed explicitly (committed arrays), as a restored checkpoint's are:
        # the first state uncommitted and a restored one committed lowered and compiled the step twice.
        self.sharding = parameter_sharding(mesh)  # replicated over a mesh; batches sharded in `_put`
        self.train, self.frozen, self.rest = (jax.tree.map(lambda a: parallel.global_array(a, self.sharding), t)
                                              for t in (self.train, self.frozen, self.rest))
        self.tx, self.step_fn, self._executables = shared_step(self.graphdef, cfg, mesh is not None)
        # one program (op by op, every zeros_like compiled on its own), placed as the step returns it
        self.opt_state = jax.jit(self.tx.init, out_shardings=self.sharding)(self.train)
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
        """Resume from the newest intact (or a given) checkpoint: parameters, optimizer state, step and the
        data iterator where it stopped (a different worker count restarts the pipeline at the step instead:
        the same batches, as each is a function of the step).

        A newer step that cannot be restored (a truncated or corrupt file) is named in one warning line
        and moved aside to STEP.damaged beside the others (kept, never deleted; orbax no longer counts
        it, so the next save of that step number is a new folder); none intact: DamagedCheckpoint."""
        steps = sorted(self.ckpt.all_steps(), reverse=True) if step is None else [step]
        if not steps:
            return False
        failed = []
        for s in steps:
            try:
                self._restore_step(s)
                break
            except _Unreadable as e:
                failed.append(e)
        else:
            self._close_data()  # the pipeline opened for the last try (its workers) goes now
            raise DamagedCheckpoint(f"{self.ckpt.directory}: no checkpoint step could be restored: "
                                    + "; ".join(map(str, failed)) + "; the step folders are left as they are")
        self._set_aside(failed)
        if os.path.isfile(self.metrics_path):  # drop log lines of steps after the checkpoint (a killed run)
            with open(self.metrics_path) as f:
                lines = [ln for ln in f if ln.strip() and json.loads(ln)["step"] <= self.step]
            with atomic_file(self.metrics_path) as f:
                f.writelines(lines)
        return True

    def _restore_step(self, step: int):
        """Restore checkpoint `step` into the trainer, item by item (so a failure names the item)."""
        meta = self._restore_item(step, "meta", ocp.args.JsonRestore())
        data = meta.get("data")
        resumable = data is not None and data["workers"] == self.workers
        self._open_data(data["start"] if resumable else int(meta["step"]))
        # restored where the live state is (replicated over the mesh), so the next step reuses the program
        abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding),
                                self._state())
        state = self._restore_item(step, "state", ocp.args.StandardRestore(abstract))
        if resumable:
            self._restore_item(step, "data", grain.checkpoint.CheckpointRestore(self._it))
        self.train, self.opt_state = state["train"], state["opt_state"]
        self.step = int(meta["step"])
        if data is not None and not resumable and jax.process_index() == 0:
            print(f"data workers {data['workers']} -> {self.workers}: the input pipeline restarts at step {self.step}")

    def _restore_item(self, step: int, name: str, arg):
        try:
            return getattr(self.ckpt.restore(step, args=ocp.args.Composite(**{name: arg})), name)
        except Exception as e:  # what a damaged file raises varies: JSON, tensorstore, ValueError, OSError
            raise_if_interrupted()  # an interrupt some library turned into its own error is an interrupt
            raise _Unreadable(step, os.path.join(str(self.ckpt.directory), str(step), name), e) from e

    def _set_aside(self, failed: list):
        """Move the damaged steps newer than the one restored aside (the lead process; the others wait)."""
        if not failed:
            return
        lead = jax.process_index() == 0
        for bad in failed:
            folder = os.path.join(str(self.ckpt.directory), str(bad.step))
            kept = _free_name(folder + ".damaged")
            if lead:
                os.replace(folder, kept)
                warnings.warn(f"{bad}: resuming from step {self.step}; the damaged step is kept as {kept}",
                              stacklevel=3)
        parallel.barrier("train-damaged-steps-set-aside")
        self.ckpt.reload()

    def save(self, force: bool = False):
        if not self.save_every:
            return
        meta, items = {"step": self.step}, {}
        if self._it is not None:  # the iterator's state, one file per process (grain's orbax handler)
            meta["data"] = {"start": self._it_start, "workers": self.workers}
            items["data"] = grain.checkpoint.CheckpointSave(self._it)
        self.ckpt.save(self.step, args=ocp.args.Composite(state=ocp.args.StandardSave(self._state()),
                                                          meta=ocp.args.JsonSave(meta), **items), force=force)

    def _open_data(self, start: int):
        """The input pipeline's iterator over steps start, start+1, ... (this process's share)."""
        self._close_data()
        self._it = iter(pipeline(self.data, self.share, start, self.cfg.steps, workers=self.workers,
                                 threads=self.threads))  # up to the schedule's end: no reading past it
        self._it_start = start

    def _next_batch(self) -> dict:
        if self._it is None:
            self._open_data(self.step)
        # plain arrays: a worker's batch arrives in shared memory, which must not outlive this step
        batch = {k: np.array(v) for k, v in next(self._it).items()}
        got = int(batch.pop("_step"))
        if got != self.step:
            raise RuntimeError(f"the input pipeline is at step {got}, training at step {self.step}")
        return batch

    def run(self, steps: int, progress: bool = True, log_every: int = 1) -> list[dict]:
        from tqdm import tqdm

        if steps > self.cfg.steps:
            raise ValueError(f"run to step {steps}: the schedule (TrainConfig.steps) ends at {self.cfg.steps}")
        os.makedirs(self.workdir, exist_ok=True)
        history = []
        t0 = time.time()
        lead = jax.process_index() == 0  # one process writes the log and draws the bar
        bar = tqdm(total=steps, initial=self.step, desc="training", unit="step", disable=not (progress and lead))
        monitor = Monitor(self.workdir, self.tensorboard, lead)
        try:
            while self.step < steps:
                raise_if_interrupted()  # a Ctrl-C a library swallowed (orbax's save, XLA) ends the run here
                m = self._one_step(self.step, self._next_batch(), t0)
                t0 = time.time()
                history.append(m)
                if self.step % log_every == 0:
                    monitor.write(self.step, m)
                if self.evaluate is not None and self.eval_every and (self.step % self.eval_every == 0
                                                                      or self.step == steps):
                    monitor.write_eval(self.step, self.evaluate(self.current_model()))
                self.save()
                bar.update(1)
                bar.set_postfix(loss=f"{m['total']:.4f}", img_s=f"{m['images_per_s']:.1f}")
        except BaseException:  # an interrupt or error: the worker processes go now, not at exit
            self._close_data()
            raise
        finally:
            monitor.close()
        if self.save_every and self.ckpt.latest_step() != self.step:
            self.save(force=True)
        self.ckpt.wait_until_finished()
        bar.close()
        monitor.plot_losses()  # WORKDIR/loss_curve.png, once the run's checkpoint is safe
        return history

    def _one_step(self, step: int, batch: dict, t0: float) -> dict:
        arrays = self._put(batch)
        rate = float(self._schedule(step))
        lr = np.float32(rate)
        if self.mesh is not None:  # every input a global array (several processes need it)
            lr = parallel.replicate(lr, self.mesh)
        args = (self.train, self.opt_state, self.frozen, self.rest, arrays, lr)
        with runtime.mesh_scope(self.mesh):
            self.train, self.opt_state, m = self._executable(args)(*args)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        bad = [k for k, v in m.items() if not math.isfinite(v)]
        if bad:
            raise NonFiniteLoss(f"step {step}: non-finite {', '.join(bad)} (total {m['total']})")
        self.step = step + 1
        b, s = arrays["images"].shape[:2]  # the global batch
        m.update(lr=rate, images=b * s, views=s, images_per_s=b * s / max(time.time() - t0, 1e-9))
        return dict(m, step=self.step)

    def _executable(self, args):
        """The jitted step; with several processes, compiled ahead for each batch shape, and then every
        process waits for the others: compile times differ by more than the 30 s that CPU collectives
        (gloo) give the others to arrive at the step's first psum."""
        if jax.process_count() == 1:
            return self.step_fn
        key = (self.mesh, *((k, v.shape, str(v.dtype)) for k, v in sorted(args[-2].items())))
        if key not in self._executables:
            self._executables[key] = self.step_fn.lower(*args).compile()
            parallel.barrier(f"train-step-compiled-{len(self._executables)}")
        return self._executables[key]

    def current_model(self) -> Model:
        """The weights being trained as a Model (on the default device), e.g. for evaluation."""
        return Model(nnx.merge(self.graphdef, *parallel.gather((self.train, self.frozen, self.rest))))

    def _put(self, batch: dict) -> dict:
        b, s = (int(v) for v in batch.pop("_global"))  # the global batch
        if self.mesh is None:
            return jax.device_put(batch, self.sharding)
        spec = NamedSharding(self.mesh, P("data", "views"))  # each process hands over only its own block
        return {k: jax.make_array_from_process_local_data(spec, v, (b, s, *v.shape[2:])) for k, v in batch.items()}

    def export(self, path: str):
        """The trained model as a saved model (`load_model(path)`)."""
        module = nnx.merge(self.graphdef, self.train, self.frozen, self.rest)
        return Model(module).save(path, overwrite=True)

    def close(self):
        self.ckpt.wait_until_finished()
        self.ckpt.close()
        self._close_data()

    def _close_data(self):
        if self._it is not None:  # worker processes and their shared memory
            self._it.close()
            self._it = None
            gc.collect()  # batches read ahead unlink their shared memory now (an interrupt exits with os._exit)


def parameter_sharding(mesh):
    """Where the step's parameters and optimiser state live: replicated over `mesh`, or on this
    process's first device (committed to it, as orbax restores them)."""
    return NamedSharding(mesh, P()) if mesh is not None else SingleDeviceSharding(jax.local_devices()[0])


def param_digest(tree) -> float:
    return float(sum(np.abs(np.asarray(x, np.float64)).sum() for x in jax.tree.leaves(tree)))
