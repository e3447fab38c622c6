"""Two local processes (4 fake CPU devices each, gloo collectives) give the single-process result."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from util import assemble_weights, rel_err

import vggt3_jax

HERE = os.path.dirname(os.path.abspath(__file__))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    weights = assemble_weights("vggt3_tiny", str(tmp_path / "w.safetensors"))
    out = tmp_path / "out.npz"
    port = str(_free_port())
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    procs = [subprocess.Popen([sys.executable, os.path.join(HERE, "multihost_worker.py"), port, str(i), weights,
                               str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=420)[0])
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n----\n".join(logs[-2:])[-4000:]

    model = vggt3_jax.load_model(weights, progress=False)
    images = np.random.default_rng(0).uniform(size=(1, 13, 3, 28, 42)).astype(np.float32)
    ref = model(images, ttt_steps=2)
    query = model.query(model.map(images[:, :12]), images[:, 12:])
    got = np.load(out)
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert rel_err(got[k], ref[k]) <= 1e-5, k
        assert rel_err(got[f"query_{k}"], query[k]) <= 1e-5, k
