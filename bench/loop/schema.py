"""The types of the command line's values, checked at start against the composed config.

The composed config (primary config plus the chosen groups: model, dataset, train, ...) is the
schema: each key's default value gives its type. A value of another type (``train.epochs=abc``)
would otherwise travel through data generation and model building and fail much later with a
``TypeError`` that names no key; :func:`type_problem` names the key, the value and the type.

Rules (Hydra has already parsed ``abc`` as a string, ``3`` as an int, ``true`` as a bool):

* int keys take ints (not bools); float keys take ints and floats; bool keys take bools;
* string keys take any scalar (a name may be all digits);
* list keys take lists, mapping keys take mappings or ``null`` (a block switched off);
* the keys of :data:`LIST_OR_WORD` take a list or one of their words, whichever their default is
  (``train.speed.bf16_stages=[backbone]`` or ``=auto``);
* ``null`` is refused for int and bool keys (no code path reads a missing count or switch) and
  accepted elsewhere; a key whose default is ``null`` or an unresolvable interpolation is
  untyped and takes anything.
"""
from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

LIST_OR_WORD: dict[str, tuple[str, ...]] = {"train.speed.bf16_stages": ("auto",)}

_TYPE_NAMES = {bool: "a bool (true/false)", int: "an int", float: "a number", str: "a string",
               list: "a list", dict: "a mapping"}


def _kind(value: Any) -> type | None:
    """The schema type of a default value (None: untyped)."""
    if value is None:
        return None
    if isinstance(value, bool):
        return bool
    if isinstance(value, int):
        return int
    if isinstance(value, float):
        return float
    if isinstance(value, str):
        return str
    if isinstance(value, (list, tuple, ListConfig)):
        return list
    if isinstance(value, (dict, DictConfig)):
        return dict
    return None


def _accepts(kind: type, value: Any) -> bool:
    if value is None:
        return kind not in (int, bool)
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is str:
        return isinstance(value, (str, int, float, bool))
    if kind is list:
        return isinstance(value, (list, tuple, ListConfig))
    return isinstance(value, (dict, DictConfig))


def _shown(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, str):
        return f"the string {value!r}"
    return f"{type(value).__name__} {value!r}"


def type_problem(cfg: DictConfig, key: str, value: Any) -> str | None:
    """A message naming ``key``, ``value`` and the expected type, or None when it fits.

    Args:
        cfg: the composed config (its values are the schema).
        key: a dotted key that exists in ``cfg``.
        value: the command line's value, as Hydra parsed it.
    """
    if isinstance(value, str) and "${" in value:
        return None  # an interpolation: its type is known only once resolved
    default = OmegaConf.select(cfg, key, throw_on_resolution_failure=False)
    if key in LIST_OR_WORD:
        if isinstance(value, (list, tuple, ListConfig)) or value in LIST_OR_WORD[key]:
            return None
        return f"{key}={value}: expected a list or one of {list(LIST_OR_WORD[key])}, got {_shown(value)}"
    kind = _kind(default)
    if kind is None or _accepts(kind, value):
        return None
    return (f"{key}={value if value is not None else 'null'}: expected {_TYPE_NAMES[kind]} (its default is "
            f"{OmegaConf.to_container(default) if isinstance(default, (DictConfig, ListConfig)) else default!r}), "
            f"got {_shown(value)}")
