"""int8 for ONNX Runtime: static QDQ quantisation of the backbone graph, calibrated on real BEV maps.

``quantize_graph(src, dst, feeds)`` runs ONNX Runtime's shape pre-processing and
``quantize_static`` (QDQ format, per-channel int8 weights, uint8 activations, MinMax calibration
on ``feeds``). Only the backbone is quantised - as only the backbone runs in bf16 by default -
because the pillar net reads raw coordinates and the head's maps are decoded at fine resolution.
Its AP change on a val split is what ``python -m bench.eval checkpoint=... runtime=onnxruntime
precision=int8`` measures (calibrated there on train-split frames; ``results/runtimes/run_ap.sh``);
until a figure is committed, treat int8 rows as speed figures with the head-map difference they
report, not as validated accuracy.
"""
from __future__ import annotations

import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np


def quantize_graph(src: Path, dst: Path, feeds: Iterable[dict[str, np.ndarray]]) -> Path:
    """Write the int8 QDQ form of ``src`` to ``dst``, calibrated on ``feeds``; returns ``dst``."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    batches = list(feeds)
    if not batches:
        raise ValueError(f"int8 quantisation of {src} needs at least one calibration frame")

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(batches)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.it, None)

    with tempfile.TemporaryDirectory(prefix="bench_int8_") as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre))
        quantize_static(str(pre), str(dst), _Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
    return dst
