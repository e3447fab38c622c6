"""eval.py end to end: synthetic scenes -> the scene format -> every protocol -> JSON and Markdown."""

import json

import jax
import numpy as np
import pytest
from util import assemble_weights

from vggt3_jax.cli import evaluate as cli


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    assert cli.main(["synthetic", str(out), "--scenes", "2", "--views", "10", "--size", "28"]) == 0
    return sorted(str(p) for p in out.iterdir())


def test_eval_runs_every_protocol(scenes, tmp_path, capsys):
    ckpt = assemble_weights("vggt3_tiny", str(tmp_path / "w.safetensors"))
    out = tmp_path / "res"
    assert cli.main(["run", *scenes, "--checkpoint", ckpt, "--output", str(out)]) == 0
    cap = capsys.readouterr()
    assert "scenes: " in cap.err and cap.out.splitlines()[-1].startswith("scored 2 scenes -> ")  # bar, summary
    assert f"on {jax.default_backend()} ({jax.device_count()} × " in cap.out.splitlines()[-1]
    res = json.loads((out / "results.json").read_text())
    s = res["scenes"]["scene_0000"]
    assert s["views"] == 10
    for group, keys in (("poses", ("ate", "rpe_trans", "rpe_rot_deg", "mAA30")), ("depth", ("abs_rel", "delta_1.25")),
                        ("pointmap", ("accuracy", "completeness", "chamfer", "normal_consistency")),
                        ("localization", ("median_rotation_deg", "median_translation", "within_10cm_10deg"))):
        assert all(np.isfinite(s[group][k]) for k in keys), (group, s[group])
    assert 0 <= s["poses"]["mAA30"] <= 1 and res["mean"]["poses.ate"] >= 0
    table = (out / "results.md").read_text()
    assert "| scene_0001 |" in table and "poses.ate" in table and "**mean**" in table


def test_eval_bad_scene_is_one_line(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path), "--checkpoint", "x.safetensors", "--output", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
