"""Every detector config builds through Hydra, wires the stages consistently and runs a CPU
training step; encoder x head by override; incompatible choices fail at construction."""
from __future__ import annotations

import pytest
import torch

from models.backbones.rpn import RPN
from models.build import build_detector, compose_model
from models.detector import Detector
from models.types import FramePredictions

CPU_MODELS = ["pointpillars_cpu", "second_lite_cpu", "centerpoint_cpu", "pillarbin_cpu", "voxelnet_cpu"]
# A 25.6 x 25.6 m range keeps these tests fast; every config derives its grids from it.
SMALL = ["model.point_cloud_range=[0.0,-12.8,-3.0,25.6,12.8,1.0]"]


def _frame(seed: int, rng) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A car-sized box of points on a sparse ground carpet, and its label."""
    g = torch.Generator().manual_seed(seed)
    box = torch.tensor([[20.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3]])
    inside = (torch.rand(400, 3, generator=g) - 0.5) * box[0, 3:6]
    c, s = torch.cos(box[0, 6]), torch.sin(box[0, 6])
    obj = torch.stack([inside[:, 0] * c - inside[:, 1] * s, inside[:, 0] * s + inside[:, 1] * c, inside[:, 2]], 1) + box[0, :3]
    ground = torch.rand(600, 3, generator=g) * torch.tensor([rng[3] - rng[0], rng[4] - rng[1], 0.1]) + \
        torch.tensor([rng[0], rng[1], -1.7])
    pts = torch.cat([torch.cat([obj, ground]), torch.rand(1000, 1, generator=g)], 1)
    return pts, box, torch.tensor([0])


@pytest.mark.parametrize("name", CPU_MODELS)
def test_cpu_config_trains_and_predicts(name):
    torch.manual_seed(0)
    cfg = compose_model(name, SMALL)
    det = build_detector(cfg)
    assert isinstance(det, Detector) and det.name == name
    assert det.encoder.out_channels == det.backbone.in_channels
    frames = [_frame(s, cfg.point_cloud_range) for s in (0, 1)]
    det.train()
    opt = torch.optim.SGD(det.parameters(), lr=1e-3)
    loss = det.loss([f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames])["loss"]
    assert torch.isfinite(loss)
    loss.backward()
    grads = [p.grad.abs().sum() for p in det.encoder.parameters() if p.grad is not None]
    assert grads and sum(grads) > 0          # gradients reach the encoder (spconv shim on CPU)
    opt.step()
    det.eval()
    preds = det.predict([frames[0][0], torch.zeros(0, 4)])   # an empty cloud in the batch
    assert len(preds) == 2 and all(isinstance(p, FramePredictions) for p in preds)
    assert preds[0].candidates.boxes.shape[1] == 7
    assert len(preds[0].detections.boxes) <= det.postprocess.max_detections


def test_head_override_and_full_configs_build():
    det = build_detector(compose_model("pointpillars", ["model/head=center"]))
    assert type(det.head).__name__ == "CenterHead" and type(det.encoder).__name__ == "PillarEncoder"
    det = build_detector(compose_model("second_lite", ["model/head=bin"]))
    assert type(det.head).__name__ == "BinHead" and type(det.encoder).__name__ == "SparseVoxelEncoder"
    pp = build_detector(compose_model("pointpillars"))
    assert (pp.encoder.grid.width, pp.encoder.grid.height) == (432, 496)
    assert pp.voxelizer.max_voxels == (16000, 40000) and pp.voxelizer.max_points_per_voxel == 32
    assert (pp.grid.width, pp.grid.height, pp.backbone.stride) == (216, 248, 2)
    cp = compose_model("centerpoint")
    assert list(cp.voxel_size) == [0.05, 0.05, 0.1] and cp.head._target_.endswith("CenterHead")


def test_incompatible_choices_fail_at_construction():
    with pytest.raises(ValueError, match="encoder.out_channels=64 does not match backbone.in_channels=32"):
        build_detector(compose_model("pointpillars", ["+model.detector.backbone.in_channels=32"]))
    # said once: the backbone's width follows the encoder's
    assert build_detector(compose_model("pointpillars_cpu", ["model.pfn_filters=[48]"])).backbone.in_channels == 48
    # 0.32 m pillars over 69.12 m are 216 cells: not a multiple of 16 (four stride-2 levels).
    with pytest.raises(ValueError, match=r"grid \(H=248, W=216\) is not divisible by the backbone's downsampling 16"):
        build_detector(compose_model("pointpillars_cpu", ["model.detector.backbone.layer_nums=[1,1,1,1]",
                                                          "model.detector.backbone.layer_strides=[2,2,2,2]",
                                                          "model.detector.backbone.num_filters=[8,8,8,8]",
                                                          "model.detector.backbone.upsample_strides=[1,2,4,8]",
                                                          "model.detector.backbone.num_upsample_filters=[8,8,8,8]"]))
    with pytest.raises(ValueError, match="layer_strides"):
        RPN(8, [1, 1], [2, 2], [8, 8], [1, 1], [8, 8])
    with pytest.raises(KeyError, match=r"no 'detector' \(or 'segmenter'\) node"):
        build_detector({"name": "x"})
