"""Checkpoint names -> the local file or folder load_model reads.

The rule, in this order:
1. "demo" is always the bundled demo model (a folder of your own named demo is `./demo`);
2. an existing path is used as it is: a folder ./facebook/VGGT-1B wins over the id of the same name;
3. an `org/name` Hugging Face model id resolves through huggingface_hub to a folder of its cache
   (config.json + weights): HF_HOME / HF_HUB_CACHE choose the cache, HF_HUB_OFFLINE=1 allows the cache only;
4. anything else does not exist.
huggingface_hub reads its environment variables once, at import; the cache folder and offline mode are
read here at call time instead and passed to it explicitly, so a process (a notebook, a test) that sets
them after huggingface_hub was imported still gets what it asked for.
"""

from __future__ import annotations

import dataclasses
import os
import re

from vggt3_jax.checkpoints.readers import WEIGHT_NAMES

DEMO_NAME = "demo"
DEMO_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "demo")  # model/, example/
DEMO_MODEL = os.path.join(DEMO_DIR, "model")
_ID_PART = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9._-]{0,94}[A-Za-z0-9_])?")  # the hub's own rule for a name
_PATH_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin", ".ckpt", ".json", ".npz")  # a file, never a repo
TRUE = ("1", "ON", "YES", "TRUE")  # huggingface_hub's spelling of a set boolean variable


@dataclasses.dataclass(frozen=True)
class Source:
    path: str  # the local file or folder to read
    line: str  # which was used, for the log / progress line
    notable: bool = False  # worth printing: a hub id, or a name that could have meant something else


@dataclasses.dataclass(frozen=True)
class HubSettings:
    cache_dir: str
    offline: bool


def is_hub_id(name: str) -> bool:
    """`org/name` as the hub spells model ids (no path syntax, no file suffix)."""
    parts = name.split("/")
    return (len(parts) == 2 and all(_ID_PART.fullmatch(p) for p in parts) and "--" not in name
            and ".." not in name and not name.lower().endswith(_PATH_SUFFIXES))


def resolve(name: str, environ=None) -> Source:
    """What the checkpoint name means (the rule in the module docstring)."""
    name = os.fspath(name)
    if name == DEMO_NAME:
        return demo_source()
    if os.path.exists(name):
        if is_hub_id(name):
            return Source(name, f"checkpoint {name}: the local folder {os.path.abspath(name)} (an existing path "
                                "wins over the Hugging Face id of the same name)", notable=True)
        return Source(name, f"checkpoint {name}: local path")
    if is_hub_id(name):
        return from_hub(name, hub_settings(os.environ if environ is None else environ))
    raise FileNotFoundError(f"checkpoint {name!r} does not exist (expected a weights file, a Hugging Face folder, "
                            "a saved model, a Hugging Face id such as facebook/VGGT-1B, or 'demo' for the "
                            "bundled demo model)")


def demo_source() -> Source:
    if not os.path.isdir(DEMO_MODEL):
        raise FileNotFoundError(f"checkpoint 'demo' names the bundled demo model, which this installation "
                                f"lacks ({DEMO_MODEL}); pass a weights file, folder or Hugging Face id")
    if os.path.exists(DEMO_NAME):  # said out loud: a folder named demo here is not what gets loaded
        return Source(DEMO_MODEL, f"checkpoint demo: the bundled demo model {DEMO_MODEL} ('demo' always names "
                                  "it; to load the local ./demo instead, pass ./demo)", notable=True)
    return Source(DEMO_MODEL, f"checkpoint demo: the bundled demo model {DEMO_MODEL}")


def hub_settings(environ) -> HubSettings:
    """The hub cache folder and offline mode as the environment says now (huggingface_hub's precedence)."""
    from huggingface_hub import constants

    home = environ.get("HF_HOME") or (os.path.join(environ["XDG_CACHE_HOME"], "huggingface")
                                      if environ.get("XDG_CACHE_HOME") else None)
    cache = (environ.get("HF_HUB_CACHE") or environ.get("HUGGINGFACE_HUB_CACHE")
             or (os.path.join(home, "hub") if home else constants.HF_HUB_CACHE))
    flag = environ.get("HF_HUB_OFFLINE") or environ.get("TRANSFORMERS_OFFLINE")
    offline = flag.upper() in TRUE if flag is not None else bool(constants.HF_HUB_OFFLINE)
    return HubSettings(os.path.expanduser(os.path.expandvars(cache)), offline)


def from_hub(repo_id: str, settings: HubSettings) -> Source:
    """The id's cached snapshot folder (weights + config.json), downloading what is missing unless offline."""
    from huggingface_hub import errors

    try:
        weights = _weights(repo_id, settings)
        config = _optional(repo_id, "config.json", settings, revision=os.path.basename(os.path.dirname(weights)))
    except errors.GatedRepoError:
        raise FileNotFoundError(_unresolved(repo_id, f"it is gated: accept its terms at https://huggingface.co/"
                                                     f"{repo_id} and log in with `hf auth login`")) from None
    except errors.RepositoryNotFoundError:
        raise FileNotFoundError(_unresolved(repo_id, "the hub has no such model (or it is private: `hf auth "
                                                     "login`); check the spelling, e.g. facebook/VGGT-1B or "
                                                     "nvidia/vgg-ttt")) from None
    except errors.LocalEntryNotFoundError:
        raise FileNotFoundError(_not_cached(repo_id, settings)) from None
    except (errors.HfHubHTTPError, errors.HFValidationError) as e:
        raise FileNotFoundError(_unresolved(repo_id, f"the hub refused it ({str(e).splitlines()[0]})")) from None
    folder = os.path.dirname(weights)
    files = " + ".join(os.path.basename(p) for p in (weights, config) if p)
    how = "offline: the cache only" if settings.offline else "the hub cache, up to date with the hub"
    return Source(folder, f"checkpoint {repo_id}: Hugging Face id -> {folder} ({files}; {how})", notable=True)


def _weights(repo_id: str, s: HubSettings) -> str:
    """The first weights file the repository has, one already in the cache first (no second 5 GB download)."""
    from huggingface_hub import errors, try_to_load_from_cache

    cached = [n for n in WEIGHT_NAMES if isinstance(try_to_load_from_cache(repo_id, n, cache_dir=s.cache_dir), str)]
    for name in cached + [n for n in WEIGHT_NAMES if n not in cached]:
        try:
            return _download(repo_id, name, s)
        except errors.LocalEntryNotFoundError:
            raise
        except errors.EntryNotFoundError:  # the hub answered: this repository has no such file
            continue
    raise FileNotFoundError(_unresolved(repo_id, f"it has none of {', '.join(WEIGHT_NAMES)}; download its "
                                                 "weights file yourself and pass its path"))


def _optional(repo_id: str, filename: str, s: HubSettings, revision: str) -> str | None:
    """filename at the weights' own commit, or None where the repository (or, offline, the cache) lacks it."""
    from huggingface_hub import errors

    try:
        return _download(repo_id, filename, s, revision=revision)
    except errors.EntryNotFoundError:  # local (offline, not cached) or remote: the weights then decide
        return None


def _download(repo_id: str, filename: str, s: HubSettings, revision: str | None = None) -> str:
    from huggingface_hub import hf_hub_download

    return hf_hub_download(repo_id, filename, revision=revision, cache_dir=s.cache_dir,
                           local_files_only=s.offline, library_name="vggt3_jax")


def _unresolved(repo_id: str, why: str) -> str:
    return f"checkpoint {repo_id!r}: no such local path, and the Hugging Face model id could not be resolved: {why}"


def _not_cached(repo_id: str, s: HubSettings) -> str:
    if s.offline:
        return _unresolved(repo_id, f"offline (HF_HUB_OFFLINE=1) and not in the hub cache {s.cache_dir}; download "
                                    f"it with `hf download {repo_id}`, point HF_HOME / HF_HUB_CACHE at the cache "
                                    "that has it, or unset HF_HUB_OFFLINE")
    return _unresolved(repo_id, f"the hub cannot be reached and it is not in the hub cache {s.cache_dir}; check "
                                f"the connection (or HF_ENDPOINT), or `hf download {repo_id}` where the hub is "
                                "reachable and point HF_HOME at that cache")
