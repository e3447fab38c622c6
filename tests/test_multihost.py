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


def _start(worker: str, args) -> list:
    """Two processes of `worker` (PORT PROCESS_ID *args(i)), 4 fake devices each, the tests' other XLA flags."""
    port = str(_free_port())
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    env["XLA_FLAGS"] = env["XLA_FLAGS"].replace("device_count=8", "device_count=4")
    assert "device_count=4" in env["XLA_FLAGS"], env["XLA_FLAGS"]
    return [subprocess.Popen([sys.executable, os.path.join(HERE, worker), port, str(i), *args(i)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]


def _wait(procs, timeout: int) -> None:
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=timeout)[0])
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), "\n----\n".join(logs)[-4000:]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    weights = assemble_weights("vggt3_tiny", str(tmp_path / "w.safetensors"))
    out = tmp_path / "out.npz"
    _wait(_start("multihost_worker.py", lambda i: [weights, str(out)]), timeout=420)

    model = vggt3_jax.load_model(weights, progress=False)
    images = np.random.default_rng(0).uniform(size=(1, 13, 3, 28, 42)).astype(np.float32)
    ref = model(images, ttt_steps=2)
    query = model.query(model.map(images[:, :12]), images[:, 12:])
    got = np.load(out)
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert rel_err(got[k], ref[k]) <= 1e-5, k
        assert rel_err(got[f"query_{k}"], query[k]) <= 1e-5, k


@pytest.mark.slow
def test_two_processes_train_as_one_and_each_reads_only_its_shard(tmp_path, monkeypatch):
    """3 training steps on a 2×4 (data × views) mesh spread over two processes, the third resumed from a
    checkpoint both wrote (model, optimizer, each process's iterator state), equal one process with 8
    devices (losses and parameters), and each process decoded only its own collection's views."""
    import collections
    import json

    from train_util import make_scenes, trainer

    from vggt3_jax.data import scenes as scene_mod
    from vggt3_jax.parallel import make_mesh
    from vggt3_jax.train.loop import param_digest

    scenes = make_scenes(tmp_path / "scenes")
    ref = trainer(scenes, tmp_path / "ref", steps=3, save_every=0, mesh=make_mesh(views=4, data=2))  # caches covis
    outs = [tmp_path / f"p{i}.json" for i in range(2)]
    procs = _start("multihost_train_worker.py", lambda i: [str(tmp_path / "mh"), str(outs[i]), *scenes])
    reads, real = [], scene_mod.read_image
    monkeypatch.setattr(scene_mod, "read_image", lambda path: reads.append(
        os.path.basename(os.path.dirname(os.path.dirname(path))) + "/" + os.path.basename(path)) or real(path))
    _wait(procs, timeout=600)  # before the reference runs: a process starved of CPU past gloo's 30 s fails
    history = ref.run(3, progress=False)
    ref.close()
    got = [json.loads(o.read_text()) for o in outs]
    for g in got:
        np.testing.assert_allclose(g["losses"], [h["total"] for h in history], rtol=1e-5)
        assert abs(g["digest"] - param_digest(ref.train)) <= 1e-6 * param_digest(ref.train)
    assert len(reads) == 3 * 2 * 4  # steps × collections × views
    # resumed at step 3 from its own iterator state, each process read its collection's 4 views, no more
    assert all(len(g["reads"]) == 4 and len(g["first"]) in (8, 12) for g in got)  # 12: step 3 read ahead
    assert collections.Counter(got[0]["reads"] + got[1]["reads"]) <= collections.Counter(reads)
    assert set(sum((g["first"] + g["reads"] for g in got), [])) == set(reads)
    data = sorted(f for f in os.listdir(tmp_path / "mh" / "checkpoints" / "2" / "data") if f.startswith("process"))
    assert data == ["process_0-of-2.json", "process_1-of-2.json"], data  # one iterator state per process
