"""Inference fast path: folded BatchNorm + channels-last computes the same maps; bf16 stays close;
the wrapped detector is a copy (training it further is unaffected)."""
from __future__ import annotations

import pytest
import torch

from models.build import build_detector, compose_model
from models.inference import InferenceDetector, fold_batchnorm

SMALL = ["model.point_cloud_range=[0.0,-12.8,-3.0,25.6,12.8,1.0]"]


def _model(name="pointpillars_cpu", head="anchor"):
    torch.manual_seed(0)
    det = build_detector(compose_model(name, SMALL + [f"model/head={head}"])).eval()
    for m in det.modules():   # non-trivial statistics so folding has something to fold
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.normal_(0, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.1)
    return det


def _cloud(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(3000, 4, generator=g) * torch.tensor([25.6, 25.6, 4.0, 1.0]) + torch.tensor([0.0, -12.8, -3.0, 0.0])


@pytest.mark.parametrize("head", ["anchor", "center", "bin"])
def test_fp32_fast_path_equals_eager(head):
    det = _model(head=head)
    pts = [_cloud(0), _cloud(1)]
    with torch.no_grad():
        ref = det(pts)
    fast = InferenceDetector(det, "fp32")
    # PFN + RPN [1, 2, 2] (2 + 3 + 3 convs) + 3 deblocks, plus any conv-BN pairs in the head
    assert fast.folded >= 1 + 8 + 3
    bns = (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)
    assert not any(isinstance(m, bns) for part in (fast.detector.encoder, fast.detector.backbone) for m in part.modules())
    out = fast(pts)
    for a, b in zip(out, ref):
        if torch.is_tensor(b):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in det.modules())     # original untouched
    assert len(fast.predict(pts)) == 2


def test_bf16_close_to_fp32():
    det = _model()
    pts = [_cloud(2)]
    ref = InferenceDetector(det, "fp32")(pts)
    out = InferenceDetector(det, "bf16")(pts)
    assert out.cls.dtype == torch.float32
    scale = ref.cls.abs().max()
    assert (out.cls - ref.cls).abs().max() < 0.05 * scale
    with pytest.raises(ValueError, match="precision='fp16'"):
        InferenceDetector(det, "fp16")


def test_bf16_stages_choose_what_runs_in_bf16():
    det = _model()
    vox = det.voxelizer([_cloud(3)])
    default = InferenceDetector(det, "bf16")                       # the backbone alone
    assert default.bf16_stages == ("backbone",)
    assert default.encode(vox).dtype == torch.float32
    feats = default.backbone(default.encode(vox))
    assert feats.dtype == torch.bfloat16
    everything = InferenceDetector(det, "bf16", bf16_stages=("encoder", "backbone", "head"))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        ref = det.encoder(vox)                                     # bf16 encoder = the encoder under autocast
    torch.testing.assert_close(everything.encode(vox), ref.float(), atol=0.05, rtol=0.05)
    assert not torch.equal(everything.encode(vox), default.encode(vox))
    assert everything(_cloud(3)[None].unbind(0)).cls.dtype == torch.float32
    with pytest.raises(ValueError, match="unknown \\['neck'\\]"):
        InferenceDetector(det, "bf16", bf16_stages=("backbone", "neck"))


def test_fold_needs_eval_mode():
    det = _model().train()
    with pytest.raises(ValueError, match="eval-mode"):
        fold_batchnorm(det)
