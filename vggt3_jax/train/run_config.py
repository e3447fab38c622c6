"""A training run's resolved configuration, kept as WORKDIR/run_config.json: what a resume is checked
against and what `train.py --run-config` starts a run from.

The file is one JSON object:

    {"format": 1,
     "args":   {the command-line settings that change what is trained, resolved: "steps", "lr", ...},
     "model":  ModelConfig.to_dict(),
     "train":  dataclasses.asdict(TrainConfig),
     "scenes": [the scene folders trained on, relative to args.data],
     "changes": [{"args.steps": [old, new], ...}, ...]}   # accepted changes, oldest first

A resume compares every key but "changes". Only the step count may grow unasked (training extended;
the cosine schedule then ends at the new count); any other difference is refused unless overridden.
"""

from __future__ import annotations

import dataclasses
import json
import os

from vggt3_jax.io.atomic import write_json

FILE = "run_config.json"
FORMAT = 1
GROWABLE = ("args.steps", "train.steps")  # keys that may increase on a resume without --override-config
ADDED = {"args.camera_only": False}  # settings recorded since: a file from before stands for this value


class ConfigChanged(ValueError):
    """A resume whose configuration differs from the one its workdir records (reported in one line)."""


def record(args: dict, model: dict, train, scenes: list[str]) -> dict:
    """The file's object (JSON types only: tuples become lists, as a saved file reads back)."""
    obj = {"format": FORMAT, "args": args, "model": model, "train": dataclasses.asdict(train), "scenes": scenes}
    return json.loads(json.dumps(obj, allow_nan=False))


def load(path: str) -> dict:
    try:
        with open(path) as f:
            obj = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT or not isinstance(obj.get("args"), dict):
        raise ValueError(f"{path}: not a train.py run configuration (format {FORMAT}); expected a {FILE}")
    return obj


def save(path: str, obj: dict):
    write_json(path, obj)  # atomic: a killed run leaves the old file or the new one


def flatten(tree, prefix: str = "") -> dict:
    """Nested dicts -> {"a.b": leaf}; lists are leaves."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out = {}
    for k, v in tree.items():
        out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


_ABSENT = "<absent>"


def differences(old: dict, new: dict) -> list[tuple[str, object, object]]:
    """(key, old, new) for every dotted key whose value differs, "changes" (the history) left out."""
    a = flatten({k: v for k, v in old.items() if k != "changes"})
    b = flatten({k: v for k, v in new.items() if k != "changes"})
    for k, v in ADDED.items():  # a file from before the setting was recorded: the value it stood for
        if k in b:
            a.setdefault(k, v)
    return [(k, a.get(k, _ABSENT), b.get(k, _ABSENT)) for k in sorted(a.keys() | b.keys())
            if a.get(k, _ABSENT) != b.get(k, _ABSENT)]


def _grows(key: str, old, new) -> bool:
    return key in GROWABLE and all(isinstance(v, int) and not isinstance(v, bool) for v in (old, new)) and new > old


def reconcile(old: dict | None, new: dict, override: bool = False, source: str = FILE) -> tuple[dict | None, list]:
    """-> (the object to save, or None if the saved one stands; the differences accepted).

    old: the saved configuration (`source`) of the run being resumed (None: a fresh run, `new` is recorded)."""
    if old is None:
        return new, []
    diffs = differences(old, new)
    if not diffs:
        return None, []
    refused = [d for d in diffs if not _grows(*d)]
    if refused and not override:
        raise ConfigChanged(f"this command's configuration differs from the run's {source}: {describe(refused)}; "
                            f"pass --override-config to resume with the new one (recorded there), or use a "
                            f"new --workdir")
    changes = [*old.get("changes", []), {k: [a, b] for k, a, b in diffs}]
    return dict(new, changes=changes), diffs


def describe(diffs: list) -> str:
    """'--lr 0.0001 -> 0.002, model.aggregator.depth 2 -> 4': command-line settings by their flag; a
    train.X that only mirrors the flag --X is left out."""
    flags = {(k[5:], a, b) for k, a, b in diffs if k.startswith("args.")}
    shown = [(k, a, b) for k, a, b in diffs if not (k.startswith("train.") and (k[6:], a, b) in flags)]
    return ", ".join(f"{_label(k)} {_show(a)} -> {_show(b)}" for k, a, b in shown)


def _label(key: str) -> str:
    return "--" + key[5:].replace("_", "-") if key.startswith("args.") else key


def _show(v) -> str:
    return v if isinstance(v, str) else "none" if v is None else json.dumps(v)


def settings_of(obj: dict, known) -> dict:
    """The command-line settings of a saved configuration, checked against the names the parser knows."""
    unknown = sorted(set(obj["args"]) - set(known))
    if unknown:
        raise ValueError(f"run configuration: unknown settings {', '.join(unknown)} (from another version?)")
    return dict(obj["args"])


def keep(workdir: str, new: dict, resuming: bool, override: bool, lead: bool = True) -> list:
    """Check `new` against WORKDIR/run_config.json when resuming (checkpoints there) and record it (the
    lead process writes): -> the differences accepted. A fresh run overwrites any file there: no state
    of an earlier run carries over."""
    path = os.path.join(workdir, FILE)
    old = load(path) if resuming and os.path.isfile(path) else None
    obj, diffs = reconcile(old, new, override, path)
    if obj is not None and lead:
        save(path, obj)
    return diffs
