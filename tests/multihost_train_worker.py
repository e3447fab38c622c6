"""One process of the two-process training test (tests/test_multihost.py): 4 fake CPU devices, gloo;
2 steps, a collective checkpoint, then a resumed trainer for step 3.

usage: python multihost_train_worker.py PORT PROCESS_ID WORKDIR OUT.json SCENE...
"""

import json
import os
import sys

os.environ["JAX_PLATFORMS"] = "cpu"  # XLA_FLAGS (4 fake devices, the tests' flags) come from test_multihost

import jax  # noqa: E402

port, pid, workdir, out_path, scenes = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5:]
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                           initialization_timeout=120)

from train_util import trainer  # noqa: E402

from vggt3_jax.data import scenes as scene_mod  # noqa: E402
from vggt3_jax.parallel import make_mesh  # noqa: E402
from vggt3_jax.train.loop import param_digest  # noqa: E402

assert jax.device_count() == 8 and jax.local_device_count() == 4
reads, real = [], scene_mod.read_image
scene_mod.read_image = lambda path: reads.append(os.path.basename(os.path.dirname(os.path.dirname(path)))
                                                 + "/" + os.path.basename(path)) or real(path)
# 2 steps, a checkpoint written by both processes (each its own iterator state), then a new trainer
# resumes from it for step 3: the three steps must equal one process's uninterrupted run
t = trainer(scenes, workdir, steps=3, save_every=2, mesh=make_mesh(views=4, data=2))
history = t.run(2, progress=False)
t.close()
first, reads = reads, []  # the resumed trainer's reads: step 3 only (the first may have read it ahead)
t = trainer(scenes, workdir, steps=3, save_every=2, mesh=make_mesh(views=4, data=2))
assert t.restore() and t.step == 2
history += t.run(3, progress=False)
digest = param_digest(jax.tree.map(lambda a: a.addressable_data(0), t.train))  # replicated: any shard is all
with open(out_path, "w") as f:
    json.dump({"losses": [h["total"] for h in history], "digest": digest, "first": first, "reads": reads}, f)
t.close()
jax.distributed.shutdown()
