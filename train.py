"""Fine-tune VGG-T³ from VGGT (or train from scratch): `python train.py --config tiny --data DIR --workdir DIR
--steps N`. `python train.py -h` lists the options."""

from vggt3_jax.cli.entry import train

if __name__ == "__main__":
    train()
