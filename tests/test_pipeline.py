"""The grain input pipeline: each step's batch in order from worker processes, the iterator's state in
the training checkpoint (exact resume), a bad file stops training with its name, and the workers end
with the training process."""

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from train_util import log_reads, make_scenes, trainer

from vggt3_jax.data import scenes as scene_mod
from vggt3_jax.data.images import InputError
from vggt3_jax.train.data import Batches
from vggt3_jax.train.pipeline import Share, pipeline

HERE = os.path.dirname(os.path.abspath(__file__))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return make_scenes(tmp_path_factory.mktemp("pipeline_scenes"))


def _same(got: dict, want: dict) -> bool:
    got = {k: v for k, v in got.items() if not k.startswith("_")}
    return sorted(got) == sorted(want) and all(np.array_equal(got[k], want[k]) for k in want)


def test_workers_yield_the_steps_batches_in_order_and_resume_from_their_state(scenes, tmp_path, monkeypatch):
    data = Batches(scenes, views=4, batch=2, seed=3)
    want = [data(s) for s in range(6)]
    monkeypatch.setattr(scene_mod, "read_image", lambda p: pytest.fail(f"the training process read {p}"))
    it = iter(pipeline(data, Share(), 1, workers=2, worker_init_fn=functools.partial(log_reads, str(tmp_path))))
    got = [next(it) for _ in range(3)]
    state = it.get_state()
    it.close()
    assert [int(g["_step"]) for g in got] == [1, 2, 3] and all(_same(g, w) for g, w in zip(got, want[1:4]))
    assert all(list(g["_global"]) == [2, 4] for g in got)
    logs = os.listdir(tmp_path)  # two worker processes did the reading (the training process none)
    assert len(logs) == 2 and all(open(tmp_path / f).read() for f in logs)
    again = iter(pipeline(data, Share(), 1, workers=2))
    again.set_state(state)
    nxt = next(again)
    again.close()
    assert int(nxt["_step"]) == 4 and _same(nxt, want[4])


def test_a_share_is_its_block_of_every_batch(scenes):
    data = Batches(scenes, views=4, batch=2, seed=5)
    whole = data(2)
    share = Share(rows=(1, 2, 2), cols=(2, 4, 4))  # the second collection, its last two views
    it = iter(pipeline(data, share, 2, threads=0))
    got = next(it)
    it.close()
    assert _same(got, {k: v[1:2, 2:4] for k, v in whole.items()}) and list(got["_global"]) == [2, 4]
    assert not share.whole and Share().whole and Share.of(None) == Share()


def test_a_bad_image_stops_the_pipeline_naming_it(scenes, tmp_path):
    copies = [shutil.copytree(s, tmp_path / os.path.basename(s)) for s in scenes]
    for f in os.listdir(copies[1] / "images"):
        (copies[1] / "images" / f).write_text("not an image")
    it = iter(pipeline(Batches([str(c) for c in copies], views=4, batch=2, seed=0), Share(), 0, workers=2))
    with pytest.raises(InputError, match=r"images/\d+\.png: not a PNG file"):
        for _ in range(8):
            next(it)
    it.close()


def test_the_checkpoint_holds_the_iterator_and_resume_is_exact(scenes, tmp_path, capsys):
    ref = trainer(scenes, tmp_path / "ref", steps=5, save_every=0)
    ref.run(5, progress=False)
    ref.close()
    first = trainer(scenes, tmp_path / "run", steps=5, save_every=1)
    first.run(3, progress=False)
    first.close()
    saved = tmp_path / "run" / "checkpoints" / "3" / "data" / "process_0-of-1.json"
    assert saved.is_file()
    shutil.copytree(tmp_path / "run", tmp_path / "run_w1")
    for workers, where in ((0, "run"), (1, "run_w1")):  # the state itself; another worker count: from the step
        t = trainer(scenes, tmp_path / where, steps=5, save_every=1, workers=workers)
        assert t.restore() and t.step == 3
        if workers == 0:
            assert t._it.get_state() == json.loads(saved.read_text())
        else:
            assert "data workers 0 -> 1: the input pipeline restarts at step 3" in capsys.readouterr().out
        t.run(5, progress=False)
        for a, b in zip(jax.tree.leaves(ref.train), jax.tree.leaves(t.train)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)
        t.close()


def test_workers_end_with_a_killed_training_process(scenes, tmp_path):
    code = (f"import functools, sys, time; sys.path.insert(0, {HERE!r})\n"
            "from train_util import log_reads\n"
            "from vggt3_jax.train.data import Batches\n"
            "from vggt3_jax.train.pipeline import Share, pipeline\n"
            "if __name__ == '__main__':\n"
            f"    d = Batches({scenes!r}, views=4, batch=2)\n"
            f"    it = iter(pipeline(d, Share(), 0, workers=2, worker_init_fn=functools.partial(log_reads, "
            f"{str(tmp_path)!r})))\n"
            "    next(it); print('ready', flush=True); time.sleep(600)\n")
    script = tmp_path / "run.py"
    script.write_text(code)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.time() + 60
    while time.time() < deadline and len(workers := [int(f[:-4]) for f in os.listdir(tmp_path)
                                                     if f.endswith(".txt")]) < 2:
        time.sleep(0.2)
    assert len(workers) == 2 and all(_alive(w) for w in workers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers), "worker processes outlived the killed training process"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False
