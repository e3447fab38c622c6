"""Every Python block of the README runs, in order, against the tiny models: a documented snippet that
breaks fails CI. The blocks name real checkpoints ("VGGT-1B", "vgg-ttt") and a photo folder; here those
are a Hugging Face-style folder of the tiny fixture VGGT weights (track head included), the bundled
(trained) demo VGG-T³ and the bundled example photos. The blocks' 294×518 random arrays become 42×70
(the tiny models' own scale, query points scaled with them): at 294×518 this test compiled ~15 programs
and took 160–270 s of the suite; each replaced text must still be in the README."""

import os
import re
import shutil

import pytest
from safetensors.numpy import load_file, save_file
from util import assemble_weights, fixture_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def python_blocks() -> list[str]:
    with open(os.path.join(ROOT, "README.md")) as f:
        return re.findall(r"```python\n(.*?)```", f.read(), flags=re.S)


# README text -> what the test runs instead (the tiny models' scale)
SHRINK = {"294, 518": "42, 70", "[[100.0, 50.0], [400.0, 250.0]]": "[[14.0, 7.0], [56.0, 35.0]]"}


def test_the_readme_has_python_blocks():
    assert len(python_blocks()) >= 5


@pytest.mark.slow
def test_every_readme_python_block_runs(tmp_path, monkeypatch):
    os.makedirs(tmp_path / "VGGT-1B")  # the tiny fixture VGGT with its track head, as VGGT-1B has one
    weights = str(tmp_path / "VGGT-1B" / "model.safetensors")
    sd = load_file(assemble_weights("vggt_tiny", weights))
    sd.update(load_file(fixture_path("vggt_track_tiny", "track_weights.safetensors")))
    save_file(sd, weights)
    shutil.copytree(os.path.join(ROOT, "vggt3_jax", "demo", "model"), tmp_path / "vgg-ttt")
    shutil.copytree(os.path.join(ROOT, "vggt3_jax", "demo", "example"), tmp_path / "photos")
    monkeypatch.chdir(tmp_path)
    blocks = python_blocks()
    for text in SHRINK:
        assert any(text in b for b in blocks), f"the README no longer holds {text!r}: update SHRINK"
    namespace: dict = {}
    for i, block in enumerate(blocks):
        for text, small in SHRINK.items():
            block = block.replace(text, small)
        try:
            exec(compile(block, f"README.md python block {i + 1}", "exec"), namespace)
        except Exception as e:  # name the block that broke
            raise AssertionError(f"README python block {i + 1} failed: {type(e).__name__}: {e}\n{block}") from e
