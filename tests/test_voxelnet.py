"""VoxelNet: its 7 point features and stacked VFE against written-out references, the three
middles (spconv = dense with tracked occupancy, outputs and gradients; BN over every cell as the
re-implementations), the paper's shapes, construction errors naming the values, the fast
inference path, anchor encode -> decode on its grid and one smoke training run (its overfit
test is tests/test_overfit.py's, voxelnet_cpu being in its STEPS)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from models.build import build_detector, compose_model
from models.encoders.voxelize import Voxelizer
from models.types import Voxels

pytest.importorskip("spconv.pytorch", reason="the sparse middle needs spconv (pip install -e '.[spconv]')")
from models.encoders.voxelnet import (
    StackedVFE,
    VoxelNetEncoder,
    voxelnet_point_features,
)

REPO = Path(__file__).resolve().parents[1]
RANGE = [0.0, -3.2, -3.0, 6.4, 3.2, 1.0]
VOXEL = [0.4, 0.4, 0.4]                       # 16 x 16 x 10 cells
SMALL = ["model.point_cloud_range=[0.0,-12.8,-3.0,25.6,12.8,1.0]"]


def _cloud(n: int = 800, seed: int = 0) -> torch.Tensor:
    """Points on a few surfaces (as LiDAR returns are) plus some scattered ones, in RANGE."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 4, generator=g)
    surface = torch.stack([u[:, 0] * 6.4, u[:, 1] * 6.4 - 3.2, -1.7 + 0.05 * u[:, 2], u[:, 3]], 1)
    wall = torch.stack([3.0 + 0.05 * u[:, 2], u[:, 1] * 6.4 - 3.2, -3.0 + 3.9 * u[:, 0], u[:, 3]], 1)
    scattered = torch.tensor(RANGE[:3] + [0.0]) + u * torch.tensor([6.4, 6.4, 4.0, 1.0])
    return torch.cat([surface[: n // 2], wall[: n // 4], scattered[: n // 4]])


def _voxels(seed: int = 0, batch: int = 2, train: bool = True) -> Voxels:
    vox = Voxelizer(RANGE, VOXEL, 6, 2000)
    return (vox.train() if train else vox.eval())([_cloud(800, seed + i) for i in range(batch)])


def _random_bn_stats(module: torch.nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.1)


def test_point_features_are_xyzr_and_offsets_to_the_voxel_mean():
    vox = _voxels(batch=1)
    feats, voxel = voxelnet_point_features(vox)
    assert feats.shape == (int(vox.num_points.sum()), 7)
    rows = []
    for v in range(len(vox.coords)):                     # the obvious way, voxel by voxel
        p = vox.features[v, : int(vox.num_points[v])]
        rows.append(torch.cat([p, p[:, :3] - p[:, :3].mean(0)], 1))
    torch.testing.assert_close(feats, torch.cat(rows), atol=1e-5, rtol=0)
    assert torch.equal(voxel, torch.repeat_interleave(torch.arange(len(vox.coords)), vox.num_points))


def test_stacked_vfe_equals_the_papers_masked_formulation():
    """Eval mode against VFE written on the padded (V, T, C) tensor with a mask, as the
    re-implementations write it: pointwise FCN, max over real points, concat, mask; FCN; max."""
    vox = _voxels(batch=2, train=False)
    assert (vox.num_points < 6).any() and (vox.num_points == 6).any()
    svfe = StackedVFE(4, (32, 128), 128).eval()
    _random_bn_stats(svfe)
    got = svfe(vox)
    v, t, _ = vox.features.shape
    mask = (torch.arange(t)[None, :] < vox.num_points[:, None])[..., None].float()        # (V, T, 1)
    mean = vox.features[..., :3].sum(1, keepdim=True) / vox.num_points[:, None, None]
    x = torch.cat([vox.features, vox.features[..., :3] - mean], 2) * mask

    def fcn(layer, x):
        bn = layer.norm
        y = F.batch_norm(x.reshape(v * t, -1) @ layer.linear.weight.T, bn.running_mean, bn.running_var,
                         bn.weight, bn.bias, eps=bn.eps)
        return torch.relu(y).reshape(v, t, -1) * mask

    for layer in svfe.vfe_layers:
        pw = fcn(layer.fcn, x)
        x = torch.cat([pw, pw.amax(1, keepdim=True).expand(-1, t, -1)], 2) * mask
    ref = fcn(svfe.fcn, x).amax(1)
    assert got.shape == (len(vox.coords), 128)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def _pair(middle: str, seed: int = 0) -> tuple[VoxelNetEncoder, VoxelNetEncoder]:
    torch.manual_seed(seed)
    sparse = VoxelNetEncoder(RANGE, VOXEL, (8, 16), 16, (8, 8, 8), middle="sparse")
    other = VoxelNetEncoder(RANGE, VOXEL, (8, 16), 16, (8, 8, 8), middle=middle)
    missing, unexpected = other.load_state_dict(sparse.state_dict(), strict=True)
    assert not missing and not unexpected                   # one state dict for every middle
    return sparse, other


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_dense_middle_is_the_sparse_middle_outputs_and_gradients(mode):
    sparse, dense = _pair("dense")
    if mode == "eval":
        _random_bn_stats(sparse)
        dense.load_state_dict(sparse.state_dict())
    sparse.train(mode == "train")
    dense.train(mode == "train")
    vox = _voxels()
    a, b = sparse(vox), dense(vox)
    assert a.shape == (2, 8 * 2, 16, 16) and sparse.out_depth == 2
    torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-4)
    assert (a == 0).float().mean() > 0.2                    # unreachable cells stay empty in both
    up = torch.randn_like(a)
    (a * up).sum().backward()
    (b * up).sum().backward()
    for (name, p), q in zip(sparse.named_parameters(), dense.parameters()):
        torch.testing.assert_close(q.grad, p.grad, atol=1e-4, rtol=1e-3, msg=name)
    if mode == "train":                                      # the same BN statistics were taken
        torch.testing.assert_close(dense.conv3[1].running_var, sparse.conv3[1].running_var)


def test_dense_all_middle_normalises_every_cell():
    """``dense_all``: Conv3d + BatchNorm3d + ReLU on the whole grid (skyhehe123/VoxelNet-pytorch's CML)."""
    _, enc = _pair("dense_all")
    enc.train()
    vox = _voxels()
    got = enc(vox)
    x = enc.vfe(vox)
    grid = torch.zeros(2, 16, 10, 16, 16)
    c = vox.coords
    grid[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = x
    for blk in (enc.conv1, enc.conv2, enc.conv3):
        bn = blk[1]
        grid = F.conv3d(grid, blk[0].weight.permute(0, 4, 1, 2, 3), stride=blk.stride, padding=blk.padding)
        grid = torch.relu(F.batch_norm(grid, None, None, bn.weight, bn.bias, training=True, eps=bn.eps))
    torch.testing.assert_close(got, grid.reshape(2, -1, 16, 16), atol=1e-4, rtol=1e-4)
    masked = VoxelNetEncoder(RANGE, VOXEL, (8, 16), 16, (8, 8, 8), middle="dense")
    masked.load_state_dict(enc.state_dict())
    empty = masked.train()(vox) == 0
    assert empty.any() and (got[empty] != 0).any()          # BN offsets reach cells no voxel reaches


def test_paper_configuration_shapes():
    det = build_detector(compose_model("voxelnet"))
    enc = det.encoder
    assert enc.grid_shape == (10, 400, 352) and enc.out_depth == 2 and enc.out_channels == 128
    assert [layer.fcn.linear.in_features for layer in enc.vfe.vfe_layers] == [7, 32]
    assert [layer.fcn.linear.out_features * 2 for layer in enc.vfe.vfe_layers] == [32, 128]
    assert enc.vfe.out_channels == 128 and det.voxelizer.max_points_per_voxel == 35
    convs = [len([m for m in b if isinstance(m, torch.nn.Conv2d)]) for b in det.backbone.blocks]
    assert convs == [4, 6, 6] and det.backbone.out_channels == 768
    assert (det.grid.width, det.grid.height) == (176, 200) and det.head.anchors.shape == (176 * 200 * 6, 7)


def test_incompatible_choices_name_the_values():
    with pytest.raises(ValueError, match="middle='nope'"):
        VoxelNetEncoder(RANGE, VOXEL, middle="nope")
    with pytest.raises(ValueError, match=r"nz=2"):
        VoxelNetEncoder([0.0, -3.2, -3.0, 6.4, 3.2, 1.0], [0.4, 0.4, 2.0])
    with pytest.raises(ValueError, match="out_channels=33 must be even"):
        VoxelNetEncoder(RANGE, VOXEL, vfe_channels=(33, 128))
    with pytest.raises(ValueError, match="middle_channels must list the 3"):
        VoxelNetEncoder(RANGE, VOXEL, middle_channels=(64, 64))
    with pytest.raises(ValueError, match="encoder.out_channels=64 does not match backbone.in_channels=128"):
        build_detector(compose_model("voxelnet", ["model.middle_channels=[64,64,32]"]))


@pytest.mark.parametrize("middle", ["sparse", "dense"])
def test_cpu_config_trains_predicts_and_handles_an_empty_cloud(middle):
    torch.manual_seed(0)
    det = build_detector(compose_model("voxelnet_cpu", SMALL + [f"model.middle={middle}"]))
    pts = torch.rand(3000, 4) * torch.tensor([25.6, 25.6, 4.0, 1.0]) + torch.tensor([0.0, -12.8, -3.0, 0.0])
    box = torch.tensor([[12.0, 1.0, -0.9, 3.9, 1.6, 1.56, 0.3]])
    loss = det.train().loss([pts, pts[:500]], [box, box[:0]], [torch.tensor([0]), torch.tensor([], dtype=torch.long)])
    loss["loss"].backward()
    assert torch.isfinite(loss["loss"]) and det.encoder.vfe.vfe_layers[0].fcn.linear.weight.grad.abs().sum() > 0
    det.eval()
    empty = det.encoder(det.voxelizer([torch.zeros(0, 4)]))
    assert empty.shape == (1, 64, 64, 64) and not empty.any()
    preds = det.predict([pts, torch.zeros(0, 4)])
    assert len(preds) == 2 and preds[0].candidates.boxes.shape[1] == 7


def test_fast_inference_path_equals_eager():
    from models.inference import InferenceDetector
    torch.manual_seed(0)
    det = build_detector(compose_model("voxelnet_cpu", SMALL)).eval()
    _random_bn_stats(det)
    pts = [torch.rand(3000, 4) * torch.tensor([25.6, 25.6, 4.0, 1.0]) + torch.tensor([0.0, -12.8, -3.0, 0.0])]
    with torch.no_grad():
        ref = det(pts)
    fast = InferenceDetector(det, "fp32")
    assert fast.folded >= 3                                  # the SVFE's three linear + BN pairs at least
    out = fast(pts)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-3)


def test_anchor_targets_decode_to_their_ground_truth_on_the_voxelnet_grid():
    det = build_detector(compose_model("voxelnet_cpu"))
    head = det.head
    gt = torch.tensor([[20.3, 3.1, -0.8, 4.1, 1.7, 1.5, 0.4], [35.0, -10.2, -0.9, 3.7, 1.6, 1.6, -1.2]])
    labels, targets = head.assign_targets([gt], [torch.tensor([0, 0])])
    pos = labels[0] > 0
    assert pos.sum() >= 2
    decoded = head.coder.decode(targets[0][pos], head.anchors[pos])
    dist = torch.cdist(decoded[:, :3], gt[:, :3]).min(1).values
    assert dist.max() < 1e-4


@pytest.mark.slow
def test_smoke_training_run(tmp_path: Path):
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    common = [f"data_dir={tmp_path / 'data'}", f"results_dir={tmp_path / 'results'}", "threads=1"]
    proc = subprocess.run([sys.executable, "-m", "bench.train", "model=voxelnet_cpu", "train=smoke",
                           "dataset=synth_tiny", *common], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = json.loads((tmp_path / "results" / "runs" / "voxelnet_cpu_synth_tiny_s0__train=smoke" / "metrics.json").read_text())
    assert rec["status"] == "completed" and len(rec["train"]["loss_history"]) == 2
    assert rec["speed"]["latency_ms"]["median"] > 0 and "Car" in rec["ap"]
