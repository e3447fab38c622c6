"""One process of the two-process test (tests/test_multihost.py): 4 fake CPU devices each, gloo collectives.

usage: python multihost_worker.py PORT PROCESS_ID WEIGHTS OUT.npz
"""

import os
import sys

os.environ["JAX_PLATFORMS"] = "cpu"  # XLA_FLAGS (4 fake devices, the tests' flags) come from test_multihost

import jax  # noqa: E402
import numpy as np  # noqa: E402

port, pid, weights, out_path = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                           initialization_timeout=120)

import vggt3_jax  # noqa: E402
from vggt3_jax import parallel  # noqa: E402

assert jax.device_count() == 8 and jax.local_device_count() == 4
model = vggt3_jax.load_model(weights, progress=False)
images = np.random.default_rng(0).uniform(size=(1, 13, 3, 28, 42)).astype(np.float32)
mesh = parallel.make_mesh(views=8)
preds = model(images, ttt_steps=2, mesh=mesh)
keys = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
host = parallel.gather({k: preds[k] for k in keys})
scene = model.map(images[:, :12], mesh=mesh)
query = parallel.gather({k: model.query(scene, images[:, 12:])[k] for k in keys})
if pid == 0:
    np.savez(out_path, **host, **{f"query_{k}": v for k, v in query.items()})
jax.distributed.shutdown()
