"""Optimiser, trainable/frozen split and the jitted train step (functional on nnx.split state)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from vggt3_jax import parallel, runtime
from vggt3_jax.checkpoints.linearization import TRAINABLE
from vggt3_jax.config.options import TRAIN_TTT_STEPS, RunOptions
from vggt3_jax.train.losses import total_loss


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    lr: float = 1e-4  # at batch 16; scaled linearly with the images per step
    ref_batch: int = 16
    warmup: int = 1000
    warmup_from: float = 0.1
    final_lr: float = 1e-6
    weight_decay: float = 0.05
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-6
    clip: float = 1.0
    trainable: str = "ttt"  # "ttt": global attention only (the paper); "all": everything (from scratch)
    ttt_steps: int = TRAIN_TTT_STEPS
    remat: str | None = "nothing_saveable"  # jax.checkpoint_policies name per block, or None


def trainable_filter(kind: str):
    """An nnx filter: the parameters fine-tuning updates."""
    def f(path, value):
        if not isinstance(value, nnx.Param):
            return False
        return kind == "all" or bool(TRAINABLE.match("/".join(map(str, path)) + "/"))

    return f


def schedule(cfg: TrainConfig, images_per_step: int):
    peak = cfg.lr * images_per_step / cfg.ref_batch
    warm = optax.linear_schedule(cfg.warmup_from * peak, peak, max(cfg.warmup, 1))
    decay = optax.cosine_decay_schedule(peak, max(cfg.steps - cfg.warmup, 1), alpha=cfg.final_lr / peak)
    return optax.join_schedules([warm, decay], [cfg.warmup])


def optimizer(cfg: TrainConfig):
    """AdamW with gradient clipping, before its learning rate: the step multiplies by -lr, an input of the
    step (from `schedule` on the host), so the compiled program does not depend on the schedule — a run
    with other --steps/--lr/--warmup (a resume that extends training, another test) reuses it."""
    return optax.chain(optax.clip_by_global_norm(cfg.clip),
                       optax.scale_by_adam(b1=cfg.b1, b2=cfg.b2, eps=cfg.eps),
                       optax.add_decayed_weights(cfg.weight_decay))


def program_config(cfg: TrainConfig) -> TrainConfig:
    """cfg without what only the host uses (the schedule): equal for runs that share the compiled step."""
    base = TrainConfig()
    return dataclasses.replace(cfg, **{f: getattr(base, f) for f in ("steps", "lr", "ref_batch", "warmup",
                                                                     "warmup_from", "final_lr")})


def split(module, kind: str):
    """-> graphdef, trainable params, frozen params, other state (fast-weight buffers)."""
    return nnx.split(module, trainable_filter(kind), nnx.Param, ...)


def _norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree.leaves(tree)))


def shared_step(graphdef, cfg: TrainConfig, sharded: bool):
    return _shared_step(graphdef, program_config(cfg), sharded)


@functools.lru_cache(maxsize=4)
def _shared_step(graphdef, cfg: TrainConfig, sharded: bool):
    """(tx, step, compiled) for this network, optimiser and layout, one per process: every Trainer built
    alike (a resumed run, the tests' several trainers) reuses the traced and compiled step instead of
    tracing it again and reloading it from the compilation cache (~20 s for the tiny test model on CPU).
    compiled: (mesh, batch shapes) -> the step compiled ahead, which several processes need."""
    tx = optimizer(cfg)
    return tx, make_step(graphdef, tx, cfg, sharded), {}


def make_step(graphdef, tx, cfg: TrainConfig, sharded: bool = False):
    """step(train, opt_state, frozen, rest, batch, lr) -> (train, opt_state, metrics); frozen/rest unchanged;
    lr: this step's learning rate (a float32 scalar, `schedule(cfg, images)(step)`).

    The loss reads the runtime's own `forward` (the inference network, precision policy included).
    sharded (on a mesh): call it under `jax.set_mesh(mesh)` (`Trainer` does): the batch is sharded over
    (data, views) and the TTT fit runs per device with a psum of its fast-weight gradients, exactly as
    in sharded inference; parameters stay replicated.
    """
    opts = RunOptions(ttt_steps=cfg.ttt_steps, remat=cfg.remat, layout=parallel.Layout() if sharded else None)

    def loss_fn(train, frozen, rest, batch):
        module = nnx.merge(graphdef, train, frozen, rest)
        inputs = runtime.Inputs(batch["images"], batch["view_mask"])
        preds, _ = runtime.forward(module, "predict", inputs, opts)
        return total_loss(preds, batch)

    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def train_step(train, opt_state, frozen, rest, batch, lr):  # the name compile logs and counts see
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(train, frozen, rest, batch)
        updates, opt_state = tx.update(grads, opt_state, train)
        updates = jax.tree.map(lambda u: (-lr * u).astype(u.dtype), updates)
        train = optax.apply_updates(train, updates)
        metrics = {**terms, "grad_norm": _norm(grads), "update_norm": _norm(updates), "param_norm": _norm(train)}
        return train, opt_state, metrics

    return train_step
