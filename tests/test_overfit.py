"""Each anchor/center detector overfits a few simulated frames on the CPU.

Frames come from the simulator (``bench.synth.generate``, HDL-64 preset) read back through
``KittiDataset``; the models are the CPU configs composed with Hydra, on a 25.6 m x 25.6 m range
and with most ground returns thinned out (1 in 8 kept), so a step takes a fraction of a second.
Asserted: the loss falls to under a fifth of its start and, after ``predict`` (score threshold,
NMS), every ground-truth box has a same-class detection with BEV IoU > 0.7.

BatchNorm: after ~100 AdamW steps on two frames the running statistics (momentum 0.1) lag the
weights they are meant to describe, and eval-mode predictions collapse although train-mode ones
are right. So, as one does after such short fits, the statistics are recomputed on the training
frames (cumulative average, no gradient) before ``predict``.
"""
from __future__ import annotations

import pytest
import torch

from bench.data.dataset import KittiDataset
from bench.geometry.iou import bev_iou
from bench.synth.generate import generate
from models.build import build_detector, compose_model

CLASSES = ["Car", "Pedestrian", "Cyclist"]
# Divisible by every grid involved: 80 pillars of 0.32 m (RPN strides 2, 2, 2), 256 voxels of
# 0.1 m (sparse stride 8, RPN strides 1, 2).
RANGE = [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]
# AdamW steps (lr 3e-3). Measured here: pointpillars_cpu clears 0.7 IoU within ~45 steps, the
# two spconv models from ~60 (centerpoint_cpu only just, 0.715); 90 leaves them a margin.
STEPS = {"pointpillars_cpu": 45, "second_lite_cpu": 90, "centerpoint_cpu": 90, "voxelnet_cpu": 90}
GROUND_Z = -1.4          # points below are ground returns (HDL-64 preset mounted at 1.73 m)


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two simulated frames with at least two labelled objects in RANGE: (points, boxes, labels) lists."""
    root = tmp_path_factory.mktemp("synth")
    generate(root, 6, sensor="hdl64", seed=0, workers=1, val_fraction=0.0, progress=False)
    ds = KittiDataset(root, "train", CLASSES, RANGE)
    picked = [s for s in (ds[i] for i in range(len(ds))) if len(s.boxes) >= 2][:2]
    assert len(picked) == 2, "the simulator gave fewer than two frames with objects in range"
    points = [torch.cat([s.points[s.points[:, 2] > GROUND_Z], s.points[s.points[:, 2] <= GROUND_Z][::8]])
              for s in picked]
    return points, [s.boxes for s in picked], [s.labels for s in picked]


def recalibrate_batchnorm(model: torch.nn.Module, points: list[torch.Tensor]) -> None:
    """Recompute every BatchNorm's running mean/var on ``points`` (one no-grad train-mode pass)."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None                                   # cumulative average over the pass
    model.train()
    with torch.no_grad():
        model(points)
    for m in norms:
        m.momentum = 0.1


@pytest.mark.slow
@pytest.mark.parametrize("name", list(STEPS))
def test_detector_overfits_simulated_frames(name, frames):
    torch.manual_seed(0)
    cfg = compose_model(name, [f"model.point_cloud_range={RANGE}", f"model.class_names={CLASSES}",
                               "model.max_voxels=[30000,30000]"])          # keep every voxel of the crop
    model = build_detector(cfg)
    points, boxes, labels = frames
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    model.train()
    history = []
    for _ in range(STEPS[name]):
        loss = model.loss(points, boxes, labels)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    first, last = sum(history[:5]) / 5, sum(history[-5:]) / 5
    assert last < 0.2 * first, f"{name}: loss {first:.3f} -> {last:.3f}"
    recalibrate_batchnorm(model, points)
    model.eval()
    preds = model.predict(points)
    for gt, lab, pred in zip(boxes, labels, preds):
        det = pred.detections
        iou = bev_iou(gt, det.boxes) if len(det.boxes) else gt.new_zeros((len(gt), 1))
        same = (lab[:, None] == det.labels[None, :]) if len(det.boxes) else torch.zeros_like(iou, dtype=torch.bool)
        best = torch.where(same, iou, torch.zeros_like(iou)).max(1).values
        assert torch.all(best > 0.7), f"{name}: best same-class BEV IoU per GT {best.tolist()}"
