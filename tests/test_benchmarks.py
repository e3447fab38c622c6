"""The benchmark scripts run where they are meant to skip or shrink: gpu.py --smoke on CPU, vs_pytorch.py
without the official source."""

import os
import sys

import pytest

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")
sys.path.insert(0, BENCH)


@pytest.mark.slow
def test_gpu_benchmark_smoke_runs_on_cpu(capsys):
    import gpu

    gpu.main(["--smoke", "--views", "2", "--no-torch"])
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith("tiny")]
    names = {" ".join(r[:2]) if r[1] == "stream" else r[0] for r in rows if r[-1].endswith("%")}
    assert names == {"tiny_ttt", "tiny_ttt stream", "tiny"}, out


def test_vs_pytorch_finds_the_official_code_or_names_what_is_missing(capsys, tmp_path, monkeypatch):
    """Without PyTorch, or without the official source, one line says which (and where it looked) and
    nothing runs; with both, the official VGGT class is the one under --official."""
    import types

    import vs_pytorch

    monkeypatch.setitem(sys.modules, "torch", None)  # an import of torch fails, installed or not
    vs_pytorch.main(["--official", str(tmp_path)])
    assert capsys.readouterr().out.strip() == "skipped: PyTorch is not installed (pip install torch)"
    monkeypatch.setitem(sys.modules, "torch", types.ModuleType("torch"))
    vs_pytorch.main(["--official", str(tmp_path)])
    out = capsys.readouterr().out.strip()
    assert out.startswith("skipped: ") and f"{tmp_path}/vggt" in out and out.count("\n") == 0, out
    models = tmp_path / "vggt" / "models"
    models.mkdir(parents=True)
    for d in (tmp_path / "vggt", models):
        (d / "__init__.py").write_text("")
    (models / "vggt.py").write_text("class VGGT:\n    ORIGIN = __file__\n")
    for name in [m for m in sys.modules if m == "vggt" or m.startswith("vggt.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "path", list(sys.path))
    cls, why = vs_pytorch._official(str(tmp_path))
    assert why is None and cls.ORIGIN == str(models / "vggt.py")


@pytest.mark.slow
def test_train_step_benchmark_smoke_measures_the_step():
    import math

    import train_step

    (row,) = train_step.main(["--smoke"])
    assert row["config"] == "tiny_ttt" and 0 < row["trainable"] < row["params"]  # only global attention trains
    assert row["flops"] > 0 and row["peak_bytes"] > 0 and row["seconds"] > 0 and math.isfinite(row["loss"])


def test_ttt_layer_benchmark_times_every_row_and_checks_the_gradients(capsys):
    import ttt_layer

    med = ttt_layer.main(["--views", "2", "--tokens", "20", "--repeat", "1"])
    assert len(med) == 4 and all(t > 0 for t in med.values())
    diffs = [float(line.rsplit(" ", 1)[1]) for line in capsys.readouterr().out.splitlines() if "rel. diff" in line]
    assert len(diffs) == 3 and max(diffs) < 1e-5  # the three gradients agree (fp32)
