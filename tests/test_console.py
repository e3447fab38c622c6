"""What the command lines say: phases with times, the device line, -v / -q, the compilation cache, warnings."""

import argparse
import logging
import os

import cv2
import jax
import numpy as np
import pytest
from jax.experimental.compilation_cache import compilation_cache

from vggt3_jax.cli import console
from vggt3_jax.cli import evaluate as eval_cli
from vggt3_jax.cli import infer as cli
from vggt3_jax.cli import train as train_cli

DEVICE = f"on {jax.default_backend()} ({jax.device_count()} × {jax.devices()[0].device_kind})"


@pytest.fixture
def own_cache(tmp_path, monkeypatch):
    """JAX as a fresh command line finds it (no cache folder set, XDG_CACHE_HOME in tmp_path), put back after."""
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    saved = {n: getattr(jax.config, n) for n in names}
    for var in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    jax.config.update("jax_compilation_cache_dir", None)
    compilation_cache.reset_cache()
    yield tmp_path / "xdg" / "vggt3_jax" / "jax_cache"
    for n, v in saved.items():
        jax.config.update(n, v)
    compilation_cache.reset_cache()


def test_bundled_run_phases_device_verbosity_and_cache(own_cache, tmp_path, capsys):
    """python infer.py three times: -v with a fresh cache, again from the cache, then -q."""
    if not os.path.isdir(os.path.join(cli.DEMO_DIR, "model")):
        pytest.skip("no bundled demo model in this checkout")
    jax.clear_caches()  # compiled in this process before: compile again, into the new cache
    assert cli.main(["--output", str(tmp_path / "a"), "-v"]) == 0
    cap = capsys.readouterr()
    out = cap.out.splitlines()
    assert out[0].startswith("loaded demo model (") and " M parameters) in " in out[0], out
    assert any(ln.startswith("compiled + ran 8 views in ") and "programs" in ln for ln in out), out
    assert any(ln.startswith(f"saved 8 views -> {tmp_path / 'a'} in ") for ln in out), out
    assert out[-1].startswith("reconstructed 8 views -> ") and DEVICE in out[-1], out[-1]
    assert out[-1].endswith(f"next: python infer.py view {tmp_path / 'a'}")
    assert f"checkpoint {os.path.join(cli.DEMO_DIR, 'model')}: local path" in cap.err  # INFO, with -v
    assert "toy" not in cap.err  # the bundled example is what the demo model is for
    assert len(os.listdir(own_cache)) > 0

    jax.clear_caches()  # as a new process would: every program from the persistent cache
    assert cli.main(["--output", str(tmp_path / "b")]) == 0
    cap = capsys.readouterr()
    ran = next(ln for ln in cap.out.splitlines() if "ran 8 views" in ln)
    assert " from the cache)" in ran, ran
    assert ": local path" not in cap.err  # INFO only with -v

    assert cli.main(["--output", str(tmp_path / "c"), "-q"]) == 0
    cap = capsys.readouterr()
    assert len(cap.out.splitlines()) == 1 and cap.out.startswith("reconstructed 8 views") and cap.err == ""


def test_no_cache_turns_the_cache_off_and_writes_no_folder(own_cache):
    fresh = lambda x: x * 3 + 1  # noqa: E731  (a program no run compiled before)
    with console.session(argparse.Namespace(no_cache=True, quiet=True, verbose=False)):
        assert jax.config.jax_enable_compilation_cache is False
        jax.block_until_ready(jax.jit(fresh)(np.arange(5.0)))
    assert not os.path.exists(os.path.dirname(own_cache))
    assert jax.config.jax_enable_compilation_cache is True  # put back
    with console.session(argparse.Namespace(no_cache=False, quiet=True, verbose=False)):
        assert jax.config.jax_compilation_cache_dir == str(own_cache)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == console.MIN_COMPILE_SECS
    assert jax.config.jax_compilation_cache_dir is None


def test_a_cache_folder_the_user_chose_is_kept(tmp_path, monkeypatch):
    before = jax.config.jax_compilation_cache_dir  # tests/conftest.py's JAX_COMPILATION_CACHE_DIR
    assert before and console.default_cache_dir() != before
    with console.session(argparse.Namespace(no_cache=False, quiet=True, verbose=False)):
        assert jax.config.jax_compilation_cache_dir == before
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert console.default_cache_dir() == str(tmp_path / "vggt3_jax" / "jax_cache")
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert console.default_cache_dir() == os.path.expanduser("~/.cache/vggt3_jax/jax_cache")


def test_the_demo_model_on_your_photos_warns(tmp_path, capsys):
    """Before the model loads; here --model vggt then fails right after loading (nothing runs)."""
    cv2.imwrite(str(tmp_path / "mine.jpg"), np.full((70, 70, 3), 128, np.uint8))
    for extra in ([], ["--checkpoint", "demo"]):
        assert cli.main([str(tmp_path / "mine.jpg"), *extra, "--model", "vggt", "--output", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.splitlines()
        assert err[0].startswith("warning: the demo model is a 6 MB toy trained on synthetic rooms"), err
        assert "--checkpoint facebook/VGGT-1B" in err[0] and "nvidia/vgg-ttt" in err[0]
        assert err[-1].startswith("error: ") and "--model vggt" in err[-1]
    assert cli.main([str(tmp_path / "mine.jpg"), "--model", "vggt", "-q", "--output", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.startswith("error: ")  # -q: errors only


def test_a_1b_model_on_cpu_warns(monkeypatch, caplog):
    class Big:
        def num_params(self):
            return 1_200_000_000

    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    with caplog.at_level(logging.WARNING, logger="vggt3_jax"):
        console.check_backend(Big(), "facebook/VGGT-1B")
    assert "facebook/VGGT-1B (1.20 B parameters) runs on the CPU backend" in caplog.text


def test_compile_line():
    assert console.ran_line("8 views", 31.24, console.Compiles(28.0, 9, 0)) == \
        "compiled + ran 8 views in 31.2 s (compiling 28.0 s: 9 programs)"
    assert console.ran_line("1 view", 2.0, console.Compiles(1.0, 1, 1)).endswith("1 program, 1 from the cache)")
    assert console.ran_line("8 views", 3.0, console.Compiles()) == "ran 8 views in 3.0 s (compiled already)"
    with console.compiling() as c:
        jax.block_until_ready(jax.jit(lambda x: x - 7)(np.arange(3.0)))
    assert c.programs >= 1 and c.seconds > 0


@pytest.mark.parametrize("argv", [["reconstruct", "x.jpg"], ["localize", "x.jpg", "--scene", "s"],
                                  ["convert", "a", "b"], ["view", "out"]])
def test_every_command_takes_v_and_q(argv):
    p = cli.build_parser()
    assert p.parse_args([*argv, "-q"]).quiet and p.parse_args([*argv, "-v"]).verbose
    with pytest.raises(SystemExit):
        p.parse_args([*argv, "-v", "-q"])
    assert eval_cli.build_parser().parse_args(["run", "s", "--checkpoint", "c", "-q", "--no-cache"]).no_cache
    assert eval_cli.build_parser().parse_args(["synthetic", "o", "-v"]).verbose
    assert train_cli.build_parser().parse_args(["--workdir", "w", "-q", "--no-cache"]).quiet
