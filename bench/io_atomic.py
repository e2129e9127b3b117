"""Atomic file writes: the one home for them.

A reader (a leaderboard, a resumed run, a user's ``cat``) must never see a half-written file,
even when the writer is killed mid-write. Each function writes to a temporary file in the
destination's directory (same filesystem, so the rename is atomic), flushes and fsyncs it, then
``os.replace`` s it onto the destination. An interrupted write leaves at most a stray
``.<name>.*.tmp<ext>`` file, never a truncated destination.

Use these for every result file: ``atomic_write_json(path, obj)``, ``atomic_write_text``,
``atomic_write_bytes``, ``atomic_torch_save(obj, path)``, and ``atomic_path(path)`` (a context
manager yielding a temporary path for writers that want a file name, e.g. ``fig.savefig``).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import torch

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "atomic_torch_save", "json_safe"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on clean exit rename it onto ``path``.

    On an exception the temporary file is removed and ``path`` is left untouched. ``suffix``
    (default: ``path``'s own suffix) lets writers that infer the format from the name (matplotlib)
    see the right extension.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    ext = suffix if suffix is not None else dest.suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=f".tmp{ext}", dir=dest.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; results should be readable
    try:
        yield tmp_path
        _fsync_file(tmp_path)
        os.replace(tmp_path, dest)
        _fsync_dir(dest.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not supported everywhere (e.g. Windows), so best effort.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode(encoding))


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN/inf floats turned into ``None`` and numpy/torch scalars into Python ones,
    so the JSON written is strict (``json.loads`` in any language reads it)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy / torch values
        return json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as strict JSON (non-finite floats become ``null``) atomically."""
    text = json.dumps(json_safe(obj), indent=indent, allow_nan=False, sort_keys=False)
    atomic_write_text(path, text + "\n")


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save(obj, path)`` atomically (a checkpoint is either the old one or the new one)."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
