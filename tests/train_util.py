"""Training-test helpers shared by the training tests: scenes, a tiny Trainer, and a hook that makes
the input pipeline's worker processes log the images they read."""

import os

from vggt3_jax.data.scenes import write_scene
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.parallel import mesh_multiples
from vggt3_jax.train.data import Batches
from vggt3_jax.train.loop import Trainer, init_model
from vggt3_jax.train.step import TrainConfig

CFG = dict(lr=2e-3, warmup=1, trainable="ttt", remat=None)


def make_scenes(folder):
    return [write_scene(str(folder / f"s{i}"), make_scene(i, 8, (28, 28))) for i in range(2)]


def trainer(scenes, workdir, steps, save_every=2, mesh=None, seed=0, workers=0, **kw):
    """kw: more Trainer arguments (evaluate, eval_every, ...)."""
    model = init_model("scratch", "tiny", seed=0)
    data = Batches(scenes, views=4, batch=2, seed=seed, multiples=mesh_multiples(mesh))
    return Trainer(model, data, str(workdir), TrainConfig(steps=steps, **CFG), save_every=save_every, mesh=mesh,
                   workers=workers, **kw)


def log_reads(folder, index, count):
    """A pipeline worker_init_fn (with functools.partial(log_reads, folder)): each image a worker reads
    is appended to folder/<pid>.txt (made when the worker starts) as scene/image."""
    from vggt3_jax.data import scenes as scene_mod

    real, log = scene_mod.read_image, os.path.join(folder, f"{os.getpid()}.txt")
    open(log, "a").close()  # the worker is there from its start

    def read(path):
        with open(log, "a") as f:
            f.write(os.path.basename(os.path.dirname(os.path.dirname(path))) + "/" + os.path.basename(path) + "\n")
        return real(path)

    scene_mod.read_image = read
