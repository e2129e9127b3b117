"""Make spconv 2.3's sparse convolutions back-propagate on a CPU-only machine.

spconv's ``indice_conv_backward`` (and friends in ``spconv.pytorch.ops``) ask for
``torch.cuda.current_stream()`` even for CPU tensors, which raises "Found no NVIDIA driver" /
"Torch not compiled with CUDA" where CUDA is absent, so training a sparse middle on a CPU fails
inside spconv. The stream is unused for CPU work, so when CUDA is not available we replace
``spconv.pytorch.ops.get_current_stream`` with one that returns 0 (the null stream). Where CUDA
is available nothing is changed. ``tests/test_encoders.py`` checks the patched ops against a
dense ``conv3d`` reference (outputs and gradients).
"""
from __future__ import annotations

import torch

_applied = False


def _null_stream() -> int:
    return 0


def apply_spconv_cpu_shim() -> bool:
    """Patch spconv for CPU backward if CUDA is unavailable; idempotent. Returns whether it is applied."""
    global _applied
    if _applied:
        return True
    if torch.cuda.is_available():
        return False
    import spconv.pytorch.ops as ops

    ops.get_current_stream = _null_stream
    _applied = True
    return True


def shim_applied() -> bool:
    return _applied
