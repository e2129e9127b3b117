"""models.second_lite.build assembles SECOND-lite from its config: a sparse voxel encoder + RPN + anchor head."""
import torch

from models.encoders.voxel import SparseVoxelEncoder
from models.heads.anchor import AnchorHead
from models.second_lite import build


def test_build_second_lite_cpu_predicts_on_a_small_cloud():
    det = build(cpu=True).eval()
    assert isinstance(det.encoder, SparseVoxelEncoder)
    assert isinstance(det.head, AnchorHead)
    torch.manual_seed(0)
    points = torch.rand(2000, 4) * torch.tensor([40.0, 40.0, 3.0, 1.0]) + torch.tensor([1.0, -20.0, -2.5, 0.0])
    (pred,) = det.predict([points])
    assert pred.candidates.boxes.shape[1] == 7
    assert torch.isfinite(pred.candidates.boxes).all()


def test_bf16_refuses_the_sparse_encoder_by_name_and_runs_the_rest():
    """spconv's CPU kernels take no bfloat16 (asked anyway, spconv fails with a bare KeyError), so
    SECOND-lite's encoder is refused by name in training and inference; its backbone and head
    still train in bf16."""
    import pytest

    from bench.loop import train_speed as T
    from models.inference import InferenceDetector

    det = build(cpu=True)
    assert det.train_bf16_capable == ("backbone", "head")
    with pytest.raises(ValueError, match=r"Detector \(encoder SparseVoxelEncoder\) cannot run \['encoder'\] in bf16; "
                                         r"its bf16 stages are \['backbone', 'head'\]"):
        T.apply(det, T.SpeedOptions(("encoder", "backbone")), "cpu")
    with pytest.raises(ValueError, match=r"bf16_stages=\['encoder', 'backbone'\]: Detector \(encoder SparseVoxelEncoder\) cannot run"):
        InferenceDetector(det, "bf16", bf16_stages=("encoder", "backbone"))
    InferenceDetector(det, "fp32", bf16_stages=("encoder", "backbone"))       # fp32: the stages are moot
    assert T.apply(det, T.SpeedOptions(("backbone", "head")), "cpu").bf16_stages == ("backbone", "head")
    seen = {}
    conv = next(m for m in det.head.modules() if isinstance(m, torch.nn.Conv2d))
    conv.register_forward_hook(lambda m, i, o: seen.update(dtype=o.dtype))
    torch.manual_seed(0)
    points = torch.rand(2000, 4) * torch.tensor([40.0, 40.0, 3.0, 1.0]) + torch.tensor([1.0, -20.0, -2.5, 0.0])
    det.train()(points[None].unbind(0))
    assert seen["dtype"] == torch.bfloat16
