"""One process per run folder: a second identical run refuses at start, naming the first.

Two runs with the same ``run_name`` would clear and write the same ``<results_dir>/runs/<run>/``
at once (``train.log`` gets every line twice, checkpoints and metrics.json interleave).
:func:`hold` takes an exclusive, non-blocking ``flock`` on ``<run_dir>/.run.lock`` for the life
of the run and writes the holder's pid, host, start time and command into it; a second process
gets :class:`RunFolderInUse` with those details. The kernel drops the lock when the holder exits,
however it exits (SIGKILL included), so a stale file never blocks a later run or ``resume=true``.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

from bench.loop.metrics import utc_now

LOCK_NAME = ".run.lock"


class RunFolderInUse(RuntimeError):
    """Another live process holds the run folder."""


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another process"
    return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}: "
            f"{info.get('command', '?')}")


@contextlib.contextmanager
def hold(run_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold ``run_dir``'s lock for the body; raises :class:`RunFolderInUse` when another holds it."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderInUse(
                f"run folder {run_dir} is in use by {_holder(path)}. Wait for that run to finish (or stop it), "
                f"or give this one another run_name=... / results_dir=...") from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": utc_now(),
                "command": " ".join(["python", "-m", "bench.train", *sys.argv[1:]])}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        try:
            yield path
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def is_held(run_dir: str | os.PathLike) -> bool:
    """Whether a live process on this host holds ``run_dir``'s lock (False with no lock file).

    A metrics.json that still says ``running`` when no process holds its folder belongs to a run
    that ended without recording why (SIGKILL, or its machine went down). The probe takes a
    shared lock for an instant, so a run starting in that instant would refuse as if in use."""
    try:
        fd = os.open(Path(run_dir) / LOCK_NAME, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
