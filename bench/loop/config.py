"""Config helpers of the loop: run names, the configuration key shared by seeds, and checking
the command line so that an unknown key fails at start *listing the valid keys*, and a value of
the wrong type at start naming the key, the value and the type (:mod:`bench.loop.schema`).

Hydra already lists the options of a config group (``model=nope`` -> "Available options in
'model': ..."); for a plain key with a typo (``trian.epochs=3``, ``train.epoch=3``) it only says
the key is not in the struct, so :func:`check_overrides` composes the config first and
:func:`explain_unknown_key` names the keys that do exist at that level.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterable, Sequence

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, ListConfig

from bench.configs import IDENTITY_KEYS, RUN_NAME_EXCLUDED, register_resolvers
from bench.loop.schema import type_problem

__all__ = ["IDENTITY_KEYS", "RUN_NAME_EXCLUDED", "register_resolvers", "config_group_key", "group_label",
           "check_overrides", "explain_unknown_key"]


def config_group_key(config: dict[str, Any]) -> str:
    """A short hash of the resolved config without its identity keys (seed, names, paths).

    Runs with equal keys differ only in seed: the leaderboard averages over them.
    """
    pruned = {k: v for k, v in config.items() if k not in IDENTITY_KEYS}
    dataset = dict(pruned.get("dataset") or {})
    dataset.pop("root", None)  # where the data lives is not what it is (name + generate say that)
    dataset.pop("cache_root", None)
    pruned["dataset"] = dataset
    pruned.pop("log", None)  # where a run logs to (TensorBoard) changes none of its results
    # Distributed settings: the collective timeout changes no result; sync_bn does, but only when
    # on, so runs with the defaults keep the key they had before the ``dist`` block existed.
    d = dict(pruned.pop("dist", None) or {})
    if d.get("sync_bn"):
        pruned["dist"] = {"sync_bn": True}
    # Evaluation precision: fp32 (or a record from before the key existed) is one configuration,
    # whatever bf16_stages says, since the stages only matter under bf16.
    ev = dict(pruned.get("eval") or {})
    if ev.get("precision", "fp32") == "fp32":
        ev.pop("precision", None)
        ev.pop("bf16_stages", None)
        pruned["eval"] = ev
    # Learning-curve keys (bench.loop.curve): evaluating during training changes no result, so
    # without until_plateau they are not configuration, and runs recorded before they existed
    # keep their key; with until_plateau they decide when training stops.
    if not (pruned.get("train") or {}).get("until_plateau"):
        for block, keys in (("train", ("until_plateau", "max_epochs", "patience", "plateau_min_delta")),
                            ("eval", ("every", "metric"))):
            if isinstance(pruned.get(block), dict):
                pruned[block] = {k: v for k, v in pruned[block].items() if k not in keys}
    # Inputs prepared by the loader (train.speed.prepare_in_loader) give the same arithmetic, bit
    # for bit (tests/test_sparse_rulebook.py): where the work runs is not configuration.
    speed = (pruned.get("train") or {}).get("speed")
    if isinstance(speed, dict) and "prepare_in_loader" in speed:
        pruned["train"] = {**pruned["train"], "speed": {k: v for k, v in speed.items() if k != "prepare_in_loader"}}
    blob = json.dumps(pruned, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def group_label(model: str, dataset: str, overrides: Iterable[str]) -> str:
    """Human label of a configuration: model, dataset and the overrides other than identity keys."""
    extra = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in IDENTITY_KEYS + ("model", "dataset")]
    return " ".join([f"{model}@{dataset}", *sorted(extra)])


def explain_unknown_key(cfg: DictConfig, dotted: str) -> str:
    """'key X not found; valid keys under Y: a, b, c' for a dotted key missing from ``cfg``."""
    parts = dotted.split(".")
    node: Any = cfg
    for depth, part in enumerate(parts):
        if isinstance(node, ListConfig) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
            continue
        if not isinstance(node, DictConfig) or part not in node:
            where = ".".join(parts[:depth]) or "<top level>"
            valid = sorted(node.keys()) if isinstance(node, DictConfig) else []
            return (f"unknown config key '{dotted}': '{part}' is not under {where}; valid keys there: "
                    f"{', '.join(map(str, valid)) or '(none: it is a value)'}. To add a new key use +{dotted}=...")
        if depth == len(parts) - 1:
            break  # the key exists; reading it would resolve interpolations such as ${hydra:...}
        node = node[part]
    return ""


def check_overrides(config_dir: str, config_name: str, argv: Sequence[str]) -> str | None:
    """Compose the config with the command line's key=value overrides (first value of a sweep)
    and return a message listing valid keys for the first unknown one, or None when all exist.

    Group choices (``model=...``) are left to Hydra, whose message lists the options.
    """
    args = [a for a in argv if "=" in a and not a.startswith("-")]
    try:
        parsed = OverridesParser.create().parse_overrides(args)
    except Exception:  # Hydra reports syntax errors itself, with position
        return None
    groups = [o for o in parsed if not o.is_hydra_override() and "/" not in o.key_or_group]
    task_groups = [f"{o.key_or_group}={_first(o)}" for o in groups if _is_group(config_dir, o.key_or_group)]
    plain = [o for o in groups if not _is_group(config_dir, o.key_or_group) and not o.is_add() and not o.is_delete()
             and not o.is_force_add()]
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=config_dir, version_base="1.3"):
            cfg = compose(config_name=config_name, overrides=task_groups)
    except Exception:  # a bad group choice: Hydra's own message (with the options) follows
        return None
    finally:
        GlobalHydra.instance().clear()

    for o in plain:
        msg = explain_unknown_key(cfg, o.key_or_group)
        if msg:
            return msg
        for value in _values(o):  # every value of a sweep: its last job must not fail late
            msg = type_problem(cfg, o.key_or_group, value)
            if msg:
                return msg
    return None


def _values(o: Any) -> list[Any]:
    """The parsed value(s) of an override (each element of a sweep)."""
    if o.is_sweep_override():
        try:
            return list(o.sweep_iterator())
        except Exception:  # noqa: BLE001 - e.g. an interval sweep: no finite list of values
            return []
    return [o.value()]


def _first(o: Any) -> str:
    v = o.value()
    if o.is_sweep_override():
        v = list(o.sweep_iterator())[0]
    return str(v)


def _is_group(config_dir: str, key: str) -> bool:
    return (Path(config_dir) / key).is_dir()
