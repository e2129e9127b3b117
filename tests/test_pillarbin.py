"""The Pillar-Bin detector: configs, the paper's caps, the ablation grid, an overfit run, speed."""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from omegaconf import OmegaConf

from bench.geometry.iou import bev_iou
from models.build import build_detector, compose_model
from models.heads.bin import BinHead
from models.pillarbin import PAPER_PILLAR_CAPS
from models.types import BEVGrid

REPO = Path(__file__).resolve().parents[1]


# --- configs ----------------------------------------------------------------------------------
def _shapes(module: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def test_pillarbin_builds_pointpillars_with_the_papers_caps_and_the_bin_head() -> None:
    torch.manual_seed(0)
    pb, pp = build_detector(compose_model("pillarbin")), build_detector(compose_model("pointpillars"))
    assert pb.voxelizer.max_voxels == (PAPER_PILLAR_CAPS["max_pillars"],) * 2
    assert pb.voxelizer.max_points_per_voxel == PAPER_PILLAR_CAPS["max_points_per_pillar"]
    # the first PFN layer reads the paper's 10 point features
    assert pb.encoder.pfn_layers[0].linear.in_features == PAPER_PILLAR_CAPS["point_features"]
    assert tuple(pb.grid) == tuple(pp.grid) and (pb.grid.width, pb.grid.height) == (216, 248)
    assert _shapes(pb.backbone) == _shapes(pp.backbone) and _shapes(pb.encoder) == _shapes(pp.encoder)
    assert isinstance(pb.head, BinHead)
    assert (pb.head.coder.bin_width, pb.head.coder.search_range) == (0.2, 0.6)


def test_pillarbin_cpu_differs_from_pointpillars_cpu_in_the_head_only() -> None:
    torch.manual_seed(0)
    pb, pp = build_detector(compose_model("pillarbin_cpu")), build_detector(compose_model("pointpillars_cpu"))
    assert pb.voxelizer.max_voxels == pp.voxelizer.max_voxels and tuple(pb.grid) == tuple(pp.grid)
    assert pb.voxelizer.max_points_per_voxel == pp.voxelizer.max_points_per_voxel
    assert _shapes(pb.encoder) == _shapes(pp.encoder) and _shapes(pb.backbone) == _shapes(pp.backbone)
    public = lambda m: {k: v for k, v in vars(m).items() if not k.startswith("_")}  # noqa: E731
    assert public(pb.postprocess) == public(pp.postprocess)
    assert isinstance(pb.head, BinHead) and not isinstance(pp.head, BinHead)


def test_full_pillarbin_predicts_on_a_real_frame(kitti_points: torch.Tensor) -> None:
    points = kitti_points
    det = build_detector(compose_model("pillarbin")).eval()
    assert isinstance(det.head, BinHead)
    assert det.voxelizer.max_voxels == (12000, 12000) and det.voxelizer.max_points_per_voxel == 100
    assert det.encoder.pfn_layers[0].linear.in_features == PAPER_PILLAR_CAPS["point_features"]
    g = det.head.grid
    assert (g.width, g.height) == (216, 248) and math.isclose(g.cell_x, 0.32)
    pred = det.predict([points])[0]
    assert pred.candidates.boxes.shape == (det.postprocess.pre_nms_top_k, 7)
    assert torch.isfinite(pred.candidates.boxes).all()


def test_every_ablation_point_builds_a_head() -> None:
    """The experiment's sweep is the paper's grid, and every point of it is a valid head."""
    exp = yaml.safe_load((REPO / "configs" / "experiment" / "pillarbin_ablation.yaml").read_text())
    assert exp["defaults"] == [{"override /model": "pillarbin_cpu"}]
    params = exp["hydra"]["sweeper"]["params"]
    grid = {k.removeprefix("model.head."): [yaml.safe_load(v) for v in str(params[k]).split(",")] for k in params}
    assert grid == {"bin_width": [0.1, 0.2, 0.4], "search_range": [0.4, 0.6, 0.8, 1.0],
                    "bin_yaw": [10, 15, 30], "templates": [True, False]}
    det_cfg = compose_model("pillarbin_cpu")
    head_cfg = OmegaConf.to_container(det_cfg.head)
    head_cfg.pop("_target_"), head_cfg.pop("_partial_")
    feats = torch.randn(1, 8, 12, 10)
    grid_bev = BEVGrid(0.0, 0.0, 6.4, 7.68, 0.64, 0.64, 10, 12)   # pillarbin_cpu's head cell size
    combos = list(itertools.product(*grid.values()))
    assert len(combos) == 72
    for values in combos:
        kw = dict(head_cfg, **dict(zip(grid, values)))
        head = BinHead(in_channels=8, grid=grid_bev, class_names=list(det_cfg.class_names), **kw)
        out = head(feats)
        assert out.x_bin.shape[1] == round(2 * kw["search_range"] / kw["bin_width"])
        assert out.yaw_bin.shape[1] == 360 // kw["bin_yaw"]
        assert out.size_res.shape[1] == (9 if kw["templates"] else 3) and out.size_bin.shape[1] == 0


def test_ablation_experiment_composes_with_the_train_config() -> None:
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=["experiment=pillarbin_ablation"], return_hydra_config=True)
    assert cfg.model.name == "pillarbin_cpu"
    assert set(cfg.hydra.sweeper.params) == {f"model.head.{k}" for k in
                                             ("bin_width", "search_range", "bin_yaw", "templates")}


# --- overfitting ------------------------------------------------------------------------------
SMALL_RANGE = [0.0, -10.24, -3.0, 20.48, 10.24, 1.0]   # 64 x 64 pillars of 0.32 m
GROUND_Z = -1.73


def synthetic_frame(boxes: torch.Tensor, gen: torch.Generator, per_box: int = 300) -> torch.Tensor:
    """Points on the sides and top of each box plus a sparse ground plane: (N, 4) LiDAR points."""
    n = len(boxes)
    local = torch.rand(n, per_box, 3, generator=gen) - 0.5
    face = torch.randint(0, 3, (n, per_box), generator=gen)      # 0: x side, 1: y side, 2: top
    sign = torch.where(torch.rand(n, per_box, generator=gen) < 0.5, -0.5, 0.5)
    for axis in range(3):
        local[..., axis] = torch.where(face == axis, sign if axis < 2 else torch.full_like(sign, 0.5), local[..., axis])
    scaled = local * boxes[:, None, 3:6]
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    xyz = torch.stack([scaled[..., 0] * c - scaled[..., 1] * s, scaled[..., 0] * s + scaled[..., 1] * c,
                       scaled[..., 2]], -1) + boxes[:, None, :3]
    obj = torch.cat([xyz.reshape(-1, 3), torch.full((n * per_box, 1), 0.5)], 1)
    g = torch.rand(1500, 2, generator=gen) * torch.tensor([20.0, 20.0]) + torch.tensor([0.2, -10.0])
    ground = torch.cat([g, torch.full((1500, 1), GROUND_Z), torch.full((1500, 1), 0.1)], 1)
    return torch.cat([obj, ground])


def on_ground(x: float, y: float, l: float, w: float, h: float, yaw: float) -> list[float]:
    return [x, y, GROUND_Z + h / 2, l, w, h, yaw]


def recalibrate_batch_norm(det: torch.nn.Module, frames: list[torch.Tensor]) -> None:
    """Re-estimate BatchNorm running statistics on the training frames (cumulative average):
    a short overfit run leaves them far from the batch statistics at momentum 0.01."""
    bns = [m for m in det.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    det.train()
    with torch.no_grad():
        for _ in range(3):
            det(frames)
    det.eval()


def test_pillarbin_overfits_a_few_synthetic_frames() -> None:
    """pillarbin_cpu (on a 20 m patch) learns 2 synthetic frames: loss falls and every object is
    detected with BEV IoU > 0.7."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    gts = [torch.tensor([on_ground(8.3, 3.1, 3.9, 1.6, 1.56, 0.4), on_ground(14.7, -4.4, 4.2, 1.7, 1.5, -2.0),
                         on_ground(5.2, -5.9, 1.76, 0.6, 1.73, 1.2)]),
           torch.tensor([on_ground(11.1, -1.3, 3.7, 1.6, 1.6, 2.9), on_ground(6.6, 6.2, 0.8, 0.6, 1.73, -0.7),
                         on_ground(16.2, 5.5, 4.0, 1.65, 1.5, 1.6)])]
    labels = [torch.tensor([0, 0, 2]), torch.tensor([0, 1, 0])]
    frames = [synthetic_frame(b, gen) for b in gts]
    cfg = compose_model("pillarbin_cpu", [f"model.point_cloud_range={SMALL_RANGE}"])
    det = build_detector(cfg)
    opt = torch.optim.AdamW(det.parameters(), lr=3e-3, weight_decay=0.0)
    det.train()
    history = []
    for _ in range(60):   # it converges by ~40 steps (loss / 100); 60 leaves a margin
        loss = det.loss(frames, gts, labels)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    assert np.mean(history[-10:]) < 0.1 * np.mean(history[:10]), (history[:10], history[-10:])
    recalibrate_batch_norm(det, frames)
    for pred, gt, lab in zip(det.predict(frames), gts, labels):
        d = pred.detections
        iou = bev_iou(d.boxes, gt)                                   # (K, M)
        same_class = d.labels[:, None] == lab[None, :]
        best = torch.where(same_class, iou, torch.zeros_like(iou)).max(0).values
        assert (best > 0.7).all(), (best, d.boxes[:5], gt)


# --- speed ------------------------------------------------------------------------------------
def network_flops(model: str, points: torch.Tensor) -> dict[str, int]:
    """FLOPs (torch's FlopCounterMode: matmuls and convolutions) of each network stage, one frame."""
    from torch.utils.flop_counter import FlopCounterMode

    det = build_detector(compose_model(model)).eval()
    flops = {}
    with torch.inference_mode():
        x = det.voxelizer([points])
        for stage in ("encoder", "backbone", "head"):
            with FlopCounterMode(display=False) as counter:
                x = getattr(det, stage)(x)
            flops[stage] = counter.get_total_flops()
    return flops


def test_pillarbin_network_costs_within_10_percent_of_pointpillars(kitti_points: torch.Tensor) -> None:
    """The deterministic side of the speed target: the bin head (one 1x1 conv) and the larger
    pillar caps add under 10 % to PointPillars' 68.6 GFLOP on a real frame."""
    points = kitti_points
    pp, pb = network_flops("pointpillars", points), network_flops("pillarbin", points)
    assert pb["backbone"] == pp["backbone"]
    assert 66e9 < sum(pp.values()) < 71e9                       # OpenPCDet's figure: 68.6 GFLOP
    assert sum(pb.values()) < 1.10 * sum(pp.values()), (pp, pb)
    assert pb["head"] < 1.25 * pp["head"]                       # 85 vs 72 output channels


@pytest.mark.benchmark(group="pillarbin-vs-pointpillars-predict")
@pytest.mark.parametrize("model", ["pointpillars", "pillarbin"])
def test_bench_predict_on_a_real_frame(benchmark, model: str, kitti_points: torch.Tensor) -> None:
    """Voxelize -> network -> decode -> NMS, batch 1, KITTI frame 000134, the fp32 inference fast
    path (models.inference). Pillar-Bin's target: within 10 % of PointPillars' latency (the paper:
    48 vs 52 FPS); compare the two rows of this group."""
    from models.inference import InferenceDetector

    points = kitti_points
    det = InferenceDetector(build_detector(compose_model(model)), precision="fp32")
    det.predict([points])                              # warm-up (allocator, first-call paths)
    pred = benchmark(lambda: det.predict([points]))
    assert torch.isfinite(pred[0].candidates.boxes).all()
