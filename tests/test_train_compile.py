"""A training run traces, lowers and compiles its step once: further steps, a checkpoint, a held-out
evaluation and a resume in the same process reuse the program (issue 22.8).

Counted through jax.monitoring's duration events of the step function itself (`train_step`): its
tracing, its lowering to StableHLO and its XLA compile requests (a persistent-cache hit is still a
request, so the count does not depend on the cache's state).
"""

import jax
import numpy as np
from flax import nnx
from jax import monitoring
from train_util import make_scenes, trainer

from vggt3_jax.config import resolve_config
from vggt3_jax.model import build_model, init_module
from vggt3_jax.nn.layers import KeyStream
from vggt3_jax.nn.vggt import VGGT
from vggt3_jax.train.monitor import HeldOut

EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
          "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
          "/jax/core/compile/backend_compile_duration": "compile"}


class StepCompilations:
    """Counts of the step's trace / lower / compile events while active."""

    def __init__(self):
        self.counts = dict.fromkeys(EVENTS.values(), 0)

    def __call__(self, event, duration, fun_name="", **_):
        if event in EVENTS and "train_step" in str(fun_name):
            self.counts[EVENTS[event]] += 1

    def __enter__(self):
        monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        monitoring.unregister_event_duration_listener(self)


def test_steps_checkpoint_eval_and_resume_compile_the_step_once(tmp_path):
    scenes = make_scenes(tmp_path / "scenes")
    held_out = HeldOut(scenes[:1], views=4)
    jax.clear_caches()  # the step may be cached from another test of this process: start from none
    with StepCompilations() as seen:
        first = trainer(scenes, tmp_path / "w", steps=3, save_every=2, evaluate=held_out, eval_every=2)
        first.run(2, progress=False)  # steps 1, 2; at step 2 an evaluation and a checkpoint
        first.close()
        resumed = trainer(scenes, tmp_path / "w", steps=3, save_every=2)
        assert resumed.restore() and resumed.step == 2
        resumed.run(3, progress=False)
        resumed.close()
    assert seen.counts == {"trace": 1, "lower": 1, "compile": 1}, seen.counts
    lines = (tmp_path / "w" / "metrics.jsonl").read_text()
    assert '"eval/' in lines  # the evaluation did run between the steps


def test_initialisation_in_one_program_equals_op_by_op():
    """init_module makes the parameters building the module eagerly makes (seeded KeyStream): the same
    random bits; a scaled initialiser (normal × std) may round its last bit otherwise once fused."""
    cfg = resolve_config("tiny_ttt")
    eager = jax.tree.leaves(nnx.state(VGGT(cfg, KeyStream(3))))
    jitted = jax.tree.leaves(nnx.state(init_module(cfg, 3)))
    assert len(eager) == len(jitted) > 100
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=3e-7, atol=0)
    assert build_model("tiny_ttt", seed=3).num_params() == sum(a.size for a in eager)
