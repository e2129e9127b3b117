"""One line for a clear error, a traceback only for a crash (or on request).

Hydra prints any exception escaping a job under ``Traceback (most recent call last):``, so an
error that already names the file, line or key and says what to do reads as a crash.
:func:`run_cli` runs a Hydra entry point so that such an error prints as one line::

    Error: <the message> (HYDRA_FULL_ERROR=1 shows the traceback)

and exits 1, while anything else keeps its full traceback. ``HYDRA_FULL_ERROR=1`` set by the
user shows every traceback, as Hydra documents.

What counts as clear (:func:`is_clear_error`): Hydra's and OmegaConf's own configuration errors,
and a ``ValueError``, ``KeyError``, ``OSError`` or ``RuntimeError`` raised from this project's
code (the innermost frame is under ``bench/`` or ``models/``; for an error from a DataLoader
worker, the innermost frame of the worker's traceback), where every such raise names the input at
fault. The same types raised inside torch or another library are crashes: traceback.
"""
from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from hydra.errors import HydraException
from omegaconf.errors import OmegaConfBaseException

REPO = Path(__file__).resolve().parents[1]
_OURS = tuple(str(REPO / d) + os.sep for d in ("bench", "models"))
_FULL = "HYDRA_FULL_ERROR"


_WORKER = "Original Traceback (most recent call last):"


def _worker_origin(exc: BaseException) -> tuple[str, str] | None:
    """(innermost file, original message) of an error a DataLoader worker raised: torch re-raises
    it in the main process with the worker's traceback as text inside the message."""
    text = str(exc)
    if _WORKER not in text:
        return None
    files = re.findall(r'File "([^"]+)", line \d+', text)
    last = text.strip().splitlines()[-1]
    return (files[-1] if files else "", last.split(": ", 1)[-1])


def _innermost_file(exc: BaseException) -> str:
    origin = _worker_origin(exc)
    if origin is not None:
        return origin[0]
    tb = exc.__traceback__
    if tb is None:
        return ""
    while tb.tb_next is not None:
        tb = tb.tb_next
    return tb.tb_frame.f_code.co_filename


def is_clear_error(exc: BaseException) -> bool:
    """True for an error whose message names what is wrong (see the module docstring)."""
    if isinstance(exc, (HydraException, OmegaConfBaseException)):
        return True
    if isinstance(exc, IndexError) or not isinstance(exc, (ValueError, KeyError, OSError, RuntimeError)):
        return False
    return _innermost_file(exc).startswith(_OURS)


def one_line(exc: BaseException) -> str:
    """'Error: <message> (HYDRA_FULL_ERROR=1 shows the traceback)' on a single line."""
    origin = _worker_origin(exc)
    text = origin[1] if origin else str(exc.args[0] if isinstance(exc, KeyError) and exc.args else exc)
    msg = " ".join(text.split())
    return f"Error: {msg or type(exc).__name__} ({_FULL}=1 shows the traceback)"


def run_cli(main: Callable[[], object]) -> None:
    """Call a ``@hydra.main`` function, printing a clear error as one line (exit status 1).

    Hydra is told to re-raise (``HYDRA_FULL_ERROR`` for the duration of the call) so the error
    reaches this function instead of Hydra's traceback printer; the user's own setting wins.
    """
    asked = os.environ.get(_FULL)
    os.environ[_FULL] = "1"
    multirun = any(a in ("-m", "--multirun") for a in sys.argv[1:])
    stderr = sys.stderr
    if not multirun:  # Hydra's "Error executing job with overrides: [...]" would be a second line
        sys.stderr = _DropJobLine(stderr)  # type: ignore[assignment]
    try:
        main()
    except Exception as e:
        if asked not in (None, "", "0") or not is_clear_error(e):
            raise
        print(one_line(e), file=stderr, flush=True)
        sys.exit(1)
    finally:
        sys.stderr = stderr
        if asked is None:
            os.environ.pop(_FULL, None)
        else:
            os.environ[_FULL] = asked


class _DropJobLine:
    """stderr without Hydra's one-job failure header (the job is the whole command line)."""

    PREFIX = "Error executing job with overrides:"

    def __init__(self, inner: TextIO) -> None:
        self._inner = inner

    def write(self, s: str) -> int:
        if s.startswith(self.PREFIX):
            return len(s)
        return self._inner.write(s)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)
