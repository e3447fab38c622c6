"""Training-test helpers shared by test_train.py and test_train_e2e.py: scenes and a tiny Trainer."""

from vggt3_jax.data.scenes import write_scene
from vggt3_jax.data.synthetic import make_scene
from vggt3_jax.parallel import mesh_multiples
from vggt3_jax.train.data import Batches
from vggt3_jax.train.loop import Trainer, init_model
from vggt3_jax.train.step import TrainConfig

CFG = dict(lr=2e-3, warmup=1, trainable="ttt", remat=None)


def make_scenes(folder):
    return [write_scene(str(folder / f"s{i}"), make_scene(i, 8, (28, 28))) for i in range(2)]


def trainer(scenes, workdir, steps, save_every=2, mesh=None, seed=0):
    model = init_model("scratch", "tiny", seed=0)
    data = Batches(scenes, views=4, batch=2, seed=seed, multiples=mesh_multiples(mesh))
    return Trainer(model, data, str(workdir), TrainConfig(steps=steps, **CFG), save_every=save_every, mesh=mesh)
