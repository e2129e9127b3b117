"""SECOND-lite: SECOND's topology (mean VFE -> spconv sparse middle -> height compression -> RPN ->
anchor head), with fewer channels and coarser voxels so that it trains on a CPU.

It has no module of its own: it is a choice of shared stages, made in
``configs/model/second_lite.yaml`` (and ``second_lite_cpu.yaml``, sized for a 2-core CPU); the
stages live in ``models/encoders/voxel.py`` (with the spconv CPU-backward shim in
``models/encoders/spconv_shim.py``), ``models/backbones/rpn.py`` and ``models/heads/anchor.py``.
"""
from __future__ import annotations

from models.build import build_detector, compose_model
from models.detector import Detector


def build(cpu: bool = True, overrides: list[str] | None = None) -> Detector:
    """SECOND-lite from its config (``second_lite_cpu`` when ``cpu``), with Hydra overrides."""
    return build_detector(compose_model("second_lite_cpu" if cpu else "second_lite", overrides))
