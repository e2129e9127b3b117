"""Make spconv 2.3's sparse convolutions back-propagate on a CPU-only machine.

spconv's ``indice_conv_backward`` (and friends in ``spconv.pytorch.ops``) ask for
``torch.cuda.current_stream()`` even for CPU tensors, which raises "Found no NVIDIA driver" /
"Torch not compiled with CUDA" where CUDA is absent, so training a sparse middle on a CPU fails
inside spconv. The stream is unused for CPU work, so when CUDA is not available we replace
``spconv.pytorch.ops.get_current_stream`` with one that returns 0 (the null stream). Where CUDA
is available nothing is changed. ``tests/test_encoders.py`` checks the patched ops against a
dense ``conv3d`` reference (outputs and gradients).

Second, on every machine: spconv 2.3.8's CPU gather-GEMM-scatter (``ops.indice_conv`` and
``ops.indice_conv_backward``) races when torch has more than one intra-op thread: outputs and
input gradients of ``SparseConv3d`` and ``SubMConv3d`` differ from run to run and from a dense
``conv3d`` at a few sites a call (``results/spconv_cpu_race/``). :func:`apply_spconv_thread_guard`
runs those two ops on one thread for CPU tensors (CUDA tensors are untouched);
``tests/test_spconv_threads.py`` checks the result against ``conv3d`` with two threads.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import torch

_applied = False
_guarded = False


def _null_stream() -> int:
    return 0


def apply_spconv_cpu_shim() -> bool:
    """Patch spconv for CPU backward if CUDA is unavailable; idempotent. Returns whether it is applied."""
    global _applied
    apply_spconv_thread_guard()
    if _applied:
        return True
    if torch.cuda.is_available():
        return False
    from spconv.pytorch import ops

    ops.get_current_stream = _null_stream
    _applied = True
    return True


def shim_applied() -> bool:
    return _applied


def _one_thread_on_cpu(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn(features, ...)`` run with one intra-op thread when ``features`` is a CPU tensor."""
    @functools.wraps(fn)
    def wrapped(features: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        threads = torch.get_num_threads()
        if features.is_cuda or threads == 1:
            return fn(features, *args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(features, *args, **kwargs)
        finally:
            torch.set_num_threads(threads)
    return wrapped


def apply_spconv_thread_guard() -> bool:
    """Run spconv's CPU ``indice_conv`` / ``indice_conv_backward`` single-threaded (see the module
    doc); idempotent. Returns whether it is applied."""
    global _guarded
    if _guarded:
        return True
    from spconv.pytorch import ops

    ops.indice_conv = _one_thread_on_cpu(ops.indice_conv)
    ops.indice_conv_backward = _one_thread_on_cpu(ops.indice_conv_backward)
    _guarded = True
    return True


def thread_guard_applied() -> bool:
    return _guarded
