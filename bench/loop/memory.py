"""Peak memory of a phase (training, inference): CPU RSS by sampling, CUDA from the allocator.

``psutil`` gives the current RSS only and the kernel's ``ru_maxrss`` is a lifetime peak that
cannot be reset, so :class:`PeakMemory` samples RSS on a background thread (default every
10 ms) between ``__enter__`` and ``__exit__`` - the main process, and separately the sum over its
children (DataLoader workers). Listing the children scans every process of the machine (psutil
reads each ``/proc/<pid>/stat``: 1.6 ms with 71 processes on the quiet development machine), which
at every 10 ms sample made each training step 1.3x longer (results/benchmarks/memory_sampler/); so the list is
refreshed every ``children_every_s`` (1 s) and only the listed children's RSS is read per sample
(0.02 ms each). CUDA peaks come from ``torch.cuda.max_memory_allocated`` /
``max_memory_reserved`` after a reset at ``__enter__``.

:meth:`PeakMemory.as_dict` returns, in MiB::

    {"cpu_rss_peak_mb": float, "cpu_rss_start_mb": float, "cpu_children_rss_peak_mb": float,
     "cuda_allocated_peak_mb": float | None, "cuda_reserved_peak_mb": float | None}
"""
from __future__ import annotations

import threading
import time
from typing import Any

import psutil
import torch

MIB = 1024.0 * 1024.0


class PeakMemory:
    """Sample the peak RSS of this process (and its children) while the context is open."""

    def __init__(self, device: str = "cpu", interval_s: float = 0.01, children_every_s: float = 1.0) -> None:
        self.device = device
        self.interval_s = interval_s
        self.children_every_s = children_every_s
        self._proc = psutil.Process()
        self._children: list[psutil.Process] = []
        self._children_listed_at = -float("inf")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.start_rss = 0
        self.peak_rss = 0
        self.peak_children_rss = 0
        self.cuda_allocated: int | None = None
        self.cuda_reserved: int | None = None

    def _sample(self, relist: bool = False) -> None:
        rss = self._proc.memory_info().rss
        self.peak_rss = max(self.peak_rss, rss)
        now = time.monotonic()
        if relist or now - self._children_listed_at >= self.children_every_s:
            try:
                self._children = self._proc.children(recursive=True)
            except psutil.Error:
                self._children = []
            self._children_listed_at = now
        children = 0
        for c in self._children:
            try:
                children += c.memory_info().rss
            except psutil.Error:  # a worker that exited since it was listed
                pass
        self.peak_children_rss = max(self.peak_children_rss, children)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._sample()

    def __enter__(self) -> "PeakMemory":
        if self._uses_cuda():
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        self.start_rss = self._proc.memory_info().rss
        self.peak_rss = self.start_rss
        self._children_listed_at = -float("inf")   # list the children at the first sample
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="peak-rss", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._sample(relist=True)
        if self._uses_cuda():
            torch.cuda.synchronize()
            self.cuda_allocated = torch.cuda.max_memory_allocated()
            self.cuda_reserved = torch.cuda.max_memory_reserved()

    def _uses_cuda(self) -> bool:
        return self.device.startswith("cuda") and torch.cuda.is_available()

    def as_dict(self) -> dict[str, Any]:
        mb = lambda b: None if b is None else round(b / MIB, 1)  # noqa: E731
        return {"cpu_rss_peak_mb": mb(self.peak_rss), "cpu_rss_start_mb": mb(self.start_rss),
                "cpu_children_rss_peak_mb": mb(self.peak_children_rss),
                "cuda_allocated_peak_mb": mb(self.cuda_allocated), "cuda_reserved_peak_mb": mb(self.cuda_reserved)}
