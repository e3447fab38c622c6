"""WORKDIR/run_config.json: the resolved configuration a training run records, the check a resume makes
against it (only --steps may grow unasked), --override-config, and a run started with --run-config."""

import json
import os

import pytest
from train_util import make_scenes

from vggt3_jax.cli.train import build_mesh, build_parser, resolve, settings, train_config, with_run_config
from vggt3_jax.config import resolve_config
from vggt3_jax.train import run_config
from vggt3_jax.train.step import TrainConfig

ARGV = ["--config", "tiny", "--data", "data", "--workdir", "run", "--steps", "2", "--views", "4", "--batch", "2",
        "--long-side", "28", "--aspect", "1:1", "--lr", "2e-3", "--warmup", "1", "--remat", "none",
        "--mesh", "none", "--trainable", "ttt"]


def _resolved(argv):
    """The record train.py makes for argv (the model's config from the preset: no model is built)."""
    args = with_run_config(build_parser().parse_args(argv), argv)
    model = resolve_config(args.config)
    args = resolve(args, model, build_mesh(args.mesh))
    return run_config.record(settings(args), model.to_dict(), train_config(args), ["s0", "s1"])


def _rec(**kw):
    args = dict(steps=2, lr=1e-4, seed=0, mesh="none")
    args.update(kw)
    train = TrainConfig(steps=args["steps"], lr=args["lr"])
    return run_config.record(args, {"aggregator": {"depth": 2}}, train, ["s0"])


def test_reconcile_accepts_more_steps_and_refuses_other_changes_in_one_line():
    old = _rec()
    assert run_config.reconcile(None, old) == (old, [])  # a fresh run records itself
    assert run_config.reconcile(old, _rec()) == (None, [])  # the same: the file stands
    saved, diffs = run_config.reconcile(old, _rec(steps=5))  # training extended
    assert saved["args"]["steps"] == 5 and saved["changes"] == [{"args.steps": [2, 5], "train.steps": [2, 5]}]
    assert run_config.describe(diffs) == "--steps 2 -> 5"  # train.steps mirrors the flag: said once
    with pytest.raises(run_config.ConfigChanged) as e:
        run_config.reconcile(old, _rec(steps=5, lr=2e-3, mesh="8x1"))
    msg = str(e.value)
    assert "\n" not in msg and "--lr 0.0001 -> 0.002" in msg and "--mesh none -> 8x1" in msg
    assert "--steps" not in msg and "train.lr" not in msg and "--override-config" in msg
    with pytest.raises(run_config.ConfigChanged, match="--steps 5 -> 2"):  # fewer steps: not an extension
        run_config.reconcile(_rec(steps=5), old)
    changed = dict(_rec(), model={"aggregator": {"depth": 4}})
    with pytest.raises(run_config.ConfigChanged, match=r"model\.aggregator\.depth 2 -> 4"):
        run_config.reconcile(old, changed)
    saved, _ = run_config.reconcile(saved, _rec(lr=2e-3), override=True)  # told to: recorded, history kept
    assert saved["args"]["lr"] == 2e-3 and len(saved["changes"]) == 2 and saved["changes"][1]["args.lr"] == [1e-4, 2e-3]


def test_keep_checks_only_a_resume_and_writes_the_file(tmp_path):
    path = tmp_path / run_config.FILE
    assert run_config.keep(str(tmp_path), _rec(), resuming=False, override=False) == []
    assert run_config.load(str(path)) == _rec() and not list(tmp_path.glob(".*.tmp"))  # written atomically
    with pytest.raises(run_config.ConfigChanged):
        run_config.keep(str(tmp_path), _rec(seed=1), resuming=True, override=False)
    assert run_config.load(str(path)) == _rec()  # a refusal changes nothing
    run_config.keep(str(tmp_path), _rec(seed=1), resuming=False, override=False)  # no checkpoint: a new run
    assert run_config.load(str(path))["args"]["seed"] == 1
    path.write_text(json.dumps({"step": 3}))
    with pytest.raises(ValueError, match="not a train.py run configuration"):
        run_config.load(str(path))


def test_a_run_from_the_saved_file_resolves_to_the_original_flags(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    os.makedirs("data")
    original = _resolved(ARGV[:-4])  # default --mesh (8 fake devices: 8x1) and --trainable
    assert original["args"]["data"] == os.path.join(os.getcwd(), "data") and original["args"]["mesh"] == "8x1"
    assert original["args"]["trainable"] == "all" and original["args"]["remat"] is None
    tiny = json.loads(json.dumps(resolve_config("tiny").to_dict()))  # as saved: tuples read back as lists
    assert original["train"]["lr"] == 2e-3 and original["model"] == tiny
    run_config.save("run/run_config.json", original)
    monkeypatch.chdir(tmp_path / "run")  # elsewhere: the data path was recorded absolute
    assert _resolved(["--run-config", "run_config.json", "--workdir", "../new"]) == original
    seeded = _resolved(["--run-config", "run_config.json", "--workdir", "../new", "--seed", "3", "--steps", "9"])
    assert run_config.describe(run_config.differences(original, seeded)) == "--seed 0 -> 3, --steps 2 -> 9"
    with pytest.raises(ValueError, match="--data and --steps needed"):
        with_run_config(build_parser().parse_args(["--workdir", "x"]), ["--workdir", "x"])


@pytest.mark.slow
def test_cli_records_the_run_refuses_a_changed_resume_and_takes_it_with_override(tmp_path, capsys):
    from vggt3_jax.cli.train import main

    scenes = make_scenes(tmp_path / "data")
    wd = tmp_path / "run"
    paths = {"data": str(tmp_path / "data"), "run": str(wd)}
    argv = [paths.get(a, a) for a in ARGV] + ["--save-every", "1", "--data-workers", "0"]
    argv[argv.index("--steps") + 1] = "1"
    assert main(argv) == 0
    saved = json.loads((wd / run_config.FILE).read_text())
    assert saved["args"]["steps"] == 1 and saved["args"]["data"] == os.path.dirname(scenes[0])
    assert saved["scenes"] == ["s0", "s1"] and saved["train"]["trainable"] == "ttt"
    assert saved["model"]["mixer"]["kind"] == "ttt" and "changes" not in saved
    capsys.readouterr()
    bumped = [*argv, "--steps", "2", "--lr", "1e-3"]  # the later flag wins in argparse
    assert main(bumped) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and "--lr 0.002 -> 0.001" in err[0], err
    assert "--steps" not in err[0] and json.loads((wd / run_config.FILE).read_text()) == saved
    assert main([*bumped, "--override-config"]) == 0
    out = capsys.readouterr().out
    assert "recorded --lr 0.002 -> 0.001, --steps 1 -> 2" in out and "resuming from step 1" in out
    now = json.loads((wd / run_config.FILE).read_text())
    assert now["args"]["lr"] == 1e-3 and now["train"]["steps"] == 2 and now["changes"][0]["args.lr"] == [2e-3, 1e-3]
    steps = [json.loads(ln)["step"] for ln in (wd / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2]
    args = with_run_config(build_parser().parse_args(r := ["--run-config", str(wd / run_config.FILE),
                                                            "--workdir", str(tmp_path / "new")]), r)
    assert settings(resolve(args, resolve_config("tiny"), build_mesh(args.mesh))) == now["args"]
