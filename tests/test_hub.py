"""Hugging Face ids: load_model("org/name") reads huggingface_hub's cache, laid out here exactly as the hub
lays it out (refs/main -> commit, snapshots/<commit>/ symlinks into blobs/), with HF_HUB_OFFLINE=1 so nothing
downloads; a local path wins over an id, "demo" is always the bundled model, an unresolvable id is one line."""

import hashlib
import json
import os

import cv2
import huggingface_hub  # imported before the environment below is set: our code must read it at call time
import jax
import numpy as np
import pytest
from huggingface_hub import errors

import vggt3_jax
from vggt3_jax.checkpoints import names
from vggt3_jax.cli import infer as cli

REPO = "tinyorg/vggt-tiny"
# what PyTorchModelHubMixin.save_pretrained writes for a tiny VGGT: not the 1B layout, so the weights decide
TINY_HUB_CONFIG = {"img_size": 70, "patch_size": 14, "embed_dim": 64}


def lay_out_cache(cache, repo_id: str, files: dict) -> str:
    """The hub's cache layout for one commit of repo_id: -> the snapshot folder."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    commit = hashlib.sha1(repo_id.encode()).hexdigest()
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    snap = repo / "snapshots" / commit
    (repo / "blobs").mkdir()
    snap.mkdir(parents=True)
    for name, data in files.items():
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.write_bytes(data)
        os.symlink(os.path.relpath(blob, snap), snap / name)
    return str(snap)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """HF_HOME in tmp_path, offline; set after huggingface_hub was imported (its constants do not see it)."""
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "XDG_CACHE_HOME", "TRANSFORMERS_OFFLINE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.chdir(tmp_path)
    return tmp_path / "hf" / "hub"


@pytest.fixture
def snapshot(cache, vggt_tiny_weights):
    with open(vggt_tiny_weights, "rb") as f:
        files = {"config.json": json.dumps(TINY_HUB_CONFIG).encode(), "model.safetensors": f.read()}
    return lay_out_cache(cache, REPO, files)


def _same_params(a, b) -> bool:
    la, lb = jax.tree.leaves(a.state), jax.tree.leaves(b.state)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_id_loads_from_the_cache_as_its_folder_does(snapshot, capsys):
    by_id = vggt3_jax.load_model(REPO)
    err = capsys.readouterr().err
    assert f"checkpoint {REPO}: Hugging Face id -> {snapshot}" in err and "offline: the cache only" in err
    assert "model.safetensors + config.json" in err
    by_path = vggt3_jax.load_model(snapshot)
    assert by_id.config == by_path.config and by_id.config.name == "tiny" and _same_params(by_id, by_path)


@pytest.mark.parametrize("name,is_id", [
    ("facebook/VGGT-1B", True), ("nvidia/vgg-ttt", True), ("org/model.v2", True),
    ("VGGT-1B", False), ("demo", False), ("a/b/c", False), ("./a/b", False), ("/abs/x", False),
    ("weights/model.safetensors", False), ("org/model.pt", False), ("org--x/y", False), ("org/..", False),
    ("-org/x", False), ("org/x.", False), ("~/x", False),
])
def test_what_counts_as_an_id(name, is_id):
    assert names.is_hub_id(name) is is_id


def test_a_local_folder_of_the_same_name_wins(snapshot, tmp_path):
    local = tmp_path / REPO  # relative to the cwd: the same spelling as the id
    local.mkdir(parents=True)
    src = names.resolve(REPO)
    assert src.path == REPO and src.notable and "local folder" in src.line
    assert "wins over the Hugging Face id" in src.line
    other = names.resolve("./" + REPO)
    assert other.path == "./" + REPO and not other.notable  # a spelled-out path: nothing to explain


def test_demo_is_always_the_bundled_model(cache, tmp_path):
    if not os.path.isdir(names.DEMO_MODEL):
        pytest.skip("no bundled demo model in this checkout")
    assert names.resolve("demo") == names.demo_source() and not names.resolve("demo").notable
    (tmp_path / "demo").mkdir()  # e.g. a folder of photos called demo
    src = names.resolve("demo")
    assert src.path == names.DEMO_MODEL and src.notable and "pass ./demo" in src.line
    assert names.resolve("./demo").path == "./demo"


def test_an_uncached_id_offline_is_one_clear_line(snapshot):
    with pytest.raises(FileNotFoundError) as e:
        vggt3_jax.load_model("facebook/VGGT-1B")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("checkpoint 'facebook/VGGT-1B': no such local path")
    assert "offline (HF_HUB_OFFLINE=1)" in msg and "hf download facebook/VGGT-1B" in msg
    assert "unset HF_HUB_OFFLINE" in msg and str(snapshot).split("/models--")[0] in msg  # the cache it looked in


@pytest.mark.parametrize("name", ["no-such-model", "weights/model.safetensors"])
def test_neither_a_path_nor_an_id_keeps_the_one_line_error(cache, name):
    with pytest.raises(FileNotFoundError, match=f"checkpoint '{name}' does not exist"):
        names.resolve(name)


def test_environment_is_read_at_call_time(monkeypatch, tmp_path):
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    env = {"HF_HOME": str(tmp_path / "home"), "HF_HUB_OFFLINE": "1"}
    assert names.hub_settings(env) == names.HubSettings(str(tmp_path / "home" / "hub"), True)
    env = {"HF_HUB_CACHE": str(tmp_path / "c"), "HF_HOME": "/elsewhere", "HF_HUB_OFFLINE": "0"}
    assert names.hub_settings(env) == names.HubSettings(str(tmp_path / "c"), False)
    assert names.hub_settings({}).cache_dir == huggingface_hub.constants.HF_HUB_CACHE  # hub's default


def _error(cls):
    """A hub error without an HTTP response (their constructors differ between versions)."""
    e = cls.__new__(cls)
    Exception.__init__(e, "404")
    return e


def _fake_hub(monkeypatch, snap, has: set, calls: list):
    def download(repo_id, filename, revision=None, cache_dir=None, local_files_only=False, library_name=None):
        calls.append((filename, revision, local_files_only))
        if filename not in has:
            raise _error(errors.EntryNotFoundError)
        os.makedirs(snap, exist_ok=True)
        path = os.path.join(snap, filename)
        open(path, "ab").close()
        return path

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", download)
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")


def test_online_takes_the_first_weights_the_repo_has_then_its_config(cache, monkeypatch):
    calls, snap = [], str(cache / "models--o--n" / "snapshots" / ("a" * 40))
    _fake_hub(monkeypatch, snap, {"model.pt", "config.json"}, calls)
    src = names.resolve("o/n")
    assert src.path == snap and "model.pt + config.json" in src.line
    assert calls == [("model.safetensors", None, False), ("model.pt", None, False), ("config.json", "a" * 40, False)]


def test_online_a_cached_weights_file_comes_first(cache, monkeypatch):
    snap = lay_out_cache(cache, "o/n", {"model.pt": b"x"})  # e.g. `hf download o/n model.pt`
    calls = []
    _fake_hub(monkeypatch, snap, {"model.pt", "model.safetensors"}, calls)
    assert names.resolve("o/n").path == snap and calls[0] == ("model.pt", None, False)  # no second download


def test_online_missing_repo_or_weights_is_one_line(cache, monkeypatch):
    _fake_hub(monkeypatch, str(cache / "s"), set(), [])
    with pytest.raises(FileNotFoundError, match="it has none of model.safetensors, model.pt"):
        names.resolve("o/n")

    def missing(*a, **k):
        raise _error(errors.RepositoryNotFoundError)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", missing)
    with pytest.raises(FileNotFoundError, match="the hub has no such model .*check the spelling"):
        names.resolve("o/n")


def test_cli_takes_an_id(snapshot, tmp_path, capsys):
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), (np.random.default_rng(0).uniform(size=(70, 70, 3)) * 255).astype(np.uint8))
    assert cli.main([str(photo), "--checkpoint", "nobody/nothing", "--output", str(tmp_path / "no")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: checkpoint 'nobody/nothing'") and err.count("\n") == 1
    assert "hf download nobody/nothing" in err and not (tmp_path / "no").exists()
    assert cli.main([str(photo), "--checkpoint", REPO, "--output", str(tmp_path / "out"), "--size", "70"]) == 0
    assert f"Hugging Face id -> {snapshot}" in capsys.readouterr().err
    assert (tmp_path / "out" / "predictions.npz").is_file()
