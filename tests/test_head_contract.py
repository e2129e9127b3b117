"""One head contract: every head is a DenseHead, checks its grid, and names its steps alike."""
from __future__ import annotations

import pytest
import torch

from models.build import build_detector, compose_model
from models.heads.base import DenseHead

HEADS = ["anchor", "center", "bin"]


@pytest.fixture(scope="module", params=HEADS)
def head(request):
    det = build_detector(compose_model("pointpillars_cpu", [f"model/head={request.param}"]))
    return det.head


def test_every_head_fills_the_contract(head):
    assert isinstance(head, DenseHead)
    for step in ("forward", "assign_targets", "loss", "decode", "check_grid"):
        assert callable(getattr(head, step))


def test_a_feature_map_off_the_grid_fails_naming_both_sizes(head):
    g = head.grid
    bad = torch.zeros(1, head_in_channels(head), g.height + 2, g.width)
    with pytest.raises(ValueError, match=rf"\({g.height + 2}, {g.width}\) does not match its grid \(H={g.height}"):
        head(bad)


def test_targets_of_an_empty_batch_give_a_finite_loss(head):
    g = head.grid
    out = head(torch.zeros(2, head_in_channels(head), g.height, g.width))
    boxes, labels = [torch.zeros(0, 7)] * 2, [torch.zeros(0, dtype=torch.long)] * 2
    head.assign_targets(boxes, labels, torch.device("cpu"))
    losses = head.loss(out, boxes, labels)
    assert torch.isfinite(losses["loss"])


def head_in_channels(head) -> int:
    conv = next(m for m in head.modules() if isinstance(m, torch.nn.Conv2d))
    return conv.in_channels


def test_a_head_that_leaves_out_a_step_cannot_be_built():
    class NoDecode(DenseHead):
        def forward(self, features):
            return features

        def assign_targets(self, gt_boxes, gt_labels, device):
            return None

        def loss(self, output, gt_boxes, gt_labels):
            return {}

    with pytest.raises(TypeError, match="decode"):
        NoDecode(grid=None, class_names=["Car"])
