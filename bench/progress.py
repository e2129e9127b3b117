"""Progress bars that suit where the output goes.

On a terminal, tqdm redraws one line with carriage returns. Anywhere else (CI, ``nohup``, a
file, a pipe) those redraws pile up as one enormous ``\\r``-joined line. :func:`progress_bar`
keeps tqdm on a terminal and otherwise writes each update as its own line, at most one every
``PROGRESS_INTERVAL_S`` seconds (plus the final state), so a log stays readable line by line.
"""
from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any, TextIO

from tqdm import tqdm

PROGRESS_INTERVAL_S = float(os.environ.get("BENCH_PROGRESS_INTERVAL_S", "30"))
"""Seconds between progress lines when stderr is not a terminal (env BENCH_PROGRESS_INTERVAL_S)."""


class LineWriter:
    """A file for tqdm that turns each redraw (``\\r`` + status) into one newline-ended line."""

    def __init__(self, inner: TextIO) -> None:
        self._inner = inner
        self._pending = ""

    def write(self, s: str) -> int:
        text = s.replace("\r", "").replace("\x1b[A", "")
        if text.strip():
            self._pending = text.rstrip("\n")
        return len(s)

    def flush(self) -> None:
        if self._pending:
            self._inner.write(self._pending + "\n")
            self._pending = ""
        self._inner.flush()


def is_terminal(stream: TextIO | None = None) -> bool:
    stream = stream if stream is not None else sys.stderr
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def progress_bar(iterable: Iterable[Any] | None = None, *, stream: TextIO | None = None, **kwargs: Any) -> Any:
    """``tqdm(iterable, **kwargs)`` on a terminal; newline-separated updates elsewhere.

    Off a terminal the bar is redrawn at most every :data:`PROGRESS_INTERVAL_S` seconds, with a
    fixed width and ``leave=True`` (the last line says how far it got).
    """
    stream = stream if stream is not None else sys.stderr
    if is_terminal(stream):
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.update(file=LineWriter(stream), mininterval=PROGRESS_INTERVAL_S, maxinterval=PROGRESS_INTERVAL_S,
                  dynamic_ncols=False, ncols=100, leave=True)
    return tqdm(iterable, **kwargs)
