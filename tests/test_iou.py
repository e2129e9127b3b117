"""Exact rotated IoU (bench.geometry.iou) against a per-pair reference polygon clipper, plus properties."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.geometry.boxes import bev_corners
from bench.geometry.iou import bev_intersection_pairs, bev_iou, image_iou, iou3d


def _clip(subject: list[tuple[float, float]], clipper: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Sutherland-Hodgman: ``subject`` clipped by the convex counter-clockwise ``clipper`` (reference only)."""
    out = subject
    for k in range(len(clipper)):
        a, b = clipper[k], clipper[(k + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break

        def side(p, a=a, b=b):
            return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

        for i in range(len(inp)):
            p, q = inp[i], inp[(i + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _area(poly: list[tuple[float, float]]) -> float:
    return 0.5 * abs(sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1]))) if len(poly) >= 3 else 0.0


def _ref_inter(a: torch.Tensor, b: torch.Tensor) -> float:
    pa = [tuple(map(float, p)) for p in bev_corners(a.double())]
    pb = [tuple(map(float, p)) for p in bev_corners(b.double())]
    return _area(_clip(pa, pb))


box = st.tuples(
    st.floats(-3, 3), st.floats(-3, 3), st.floats(-1, 1),          # x, y, z
    st.floats(0.2, 5), st.floats(0.2, 3), st.floats(0.2, 2),      # l, w, h
    st.floats(-math.pi, math.pi))
boxes = st.lists(box, min_size=1, max_size=6).map(lambda r: torch.tensor(r, dtype=torch.float64))


@settings(max_examples=60, deadline=None)
@given(boxes, boxes)
def test_bev_iou_matches_reference_clipper(a, b):
    got = bev_iou(a, b)
    for i in range(len(a)):
        for j in range(len(b)):
            inter = _ref_inter(a[i], b[j])
            ref = inter / (float(a[i, 3] * a[i, 4] + b[j, 3] * b[j, 4]) - inter)
            assert got[i, j].item() == pytest.approx(ref, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(boxes, boxes)
def test_iou_properties(a, b):
    for fn in (bev_iou, iou3d):
        ab, ba = fn(a, b), fn(b, a)
        torch.testing.assert_close(ab, ba.T, atol=1e-12, rtol=0)
        assert ((ab >= 0) & (ab <= 1)).all()
        torch.testing.assert_close(torch.diagonal(fn(a, a)), torch.ones(len(a), dtype=a.dtype), atol=1e-9, rtol=0)
        flipped = a.clone()
        flipped[:, 6] += math.pi
        torch.testing.assert_close(fn(flipped, b), ab, atol=1e-9, rtol=0)


@settings(max_examples=30, deadline=None)
@given(boxes)
def test_pairs_equal_diagonal_and_iou3d_height_factor(a):
    b = a.flip(0)
    inter = bev_intersection_pairs(a, b)
    ref = torch.tensor([_ref_inter(a[i], b[i]) for i in range(len(a))], dtype=torch.float64)
    torch.testing.assert_close(inter, ref, atol=1e-9, rtol=0)
    # iou3d from the BEV intersection times the z overlap
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bot = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    iv = inter * (top - bot).clamp_min(0)
    ref3 = iv / (a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - iv)
    torch.testing.assert_close(torch.diagonal(iou3d(a, b)), ref3, atol=1e-9, rtol=0)


def test_known_values_and_monte_carlo():
    # unit square vs the same square turned 45 degrees: intersection 2 (sqrt 2 - 1)
    s = torch.tensor([[0, 0, 0, 1, 1, 1, 0.0], [0, 0, 0, 1, 1, 1, math.pi / 4]])
    inter = bev_intersection_pairs(s[:1], s[1:]).item()
    assert inter == pytest.approx(2 * (math.sqrt(2) - 1), abs=1e-6)
    # dense Monte-Carlo estimate of a random pair's IoU
    rng = np.random.default_rng(0)
    a = torch.tensor([[0.3, -0.2, 0, 4.0, 1.8, 1.5, 0.4]])
    b = torch.tensor([[1.0, 0.4, 0.2, 3.5, 2.0, 1.5, -0.7]])
    pts = torch.from_numpy(rng.uniform(-4, 4, size=(400_000, 2))).float()
    from bench.geometry.boxes import points_in_boxes
    p3 = torch.cat([pts, torch.zeros(len(pts), 1)], 1)
    flat = torch.cat([a, b]).clone()
    flat[:, 2] = 0
    flat[:, 5] = 1
    inside = points_in_boxes(p3, flat)
    mc = (inside[:, 0] & inside[:, 1]).sum().item() / (inside[:, 0] | inside[:, 1]).sum().item()
    assert bev_iou(a, b).item() == pytest.approx(mc, abs=5e-3)


def test_disjoint_touching_and_empty():
    a = torch.tensor([[0, 0, 0, 2, 2, 2, 0.0]])
    assert bev_iou(a, torch.tensor([[2, 0, 0, 2, 2, 2, 0.0]])).item() == pytest.approx(0, abs=1e-12)
    assert bev_iou(a, torch.tensor([[50, 0, 0, 2, 2, 2, 0.0]])).item() == 0
    assert iou3d(a, torch.tensor([[0, 0, 5, 2, 2, 2, 0.0]])).item() == 0  # same footprint, no z overlap
    assert bev_iou(a, torch.zeros((0, 7))).shape == (1, 0)
    assert bev_iou(torch.zeros((0, 7)), a).shape == (0, 1)
    assert bev_intersection_pairs(torch.zeros((0, 7)), torch.zeros((0, 7))).shape == (0,)
    # collinear shared edges (degenerate crossings): 2 m^2 of 6 m^2, also when both are turned
    for yaw in (0.0, 0.3, math.pi / 2):
        c, s_ = math.cos(yaw), math.sin(yaw)
        p = torch.tensor([[0, 0, 0, 2, 2, 2, yaw]], dtype=torch.float64)
        q = torch.tensor([[c, s_, 0, 2, 2, 2, yaw]], dtype=torch.float64)
        assert bev_iou(p, q).item() == pytest.approx(1 / 3, abs=1e-9)
    # contained box: IoU is the area ratio
    assert bev_iou(a, torch.tensor([[0, 0, 0, 1, 1, 2, 0.7]])).item() == pytest.approx(0.25, abs=1e-9)


def test_dtype_and_device_follow_input():
    a = torch.tensor([[0, 0, 0, 2, 2, 2, 0.0]], dtype=torch.float32)
    assert bev_iou(a, a).dtype == torch.float32
    if torch.cuda.is_available():
        assert bev_iou(a.cuda(), a.cuda()).device.type == "cuda"


def test_image_iou_criteria():
    a = torch.tensor([[0, 0, 10, 10.0]], dtype=torch.float64)
    b = torch.tensor([[5, 5, 25, 15.0], [10, 0, 20, 10.0]], dtype=torch.float64)
    torch.testing.assert_close(image_iou(a, b), torch.tensor([[25 / (100 + 200 - 25), 0.0]], dtype=torch.float64))
    torch.testing.assert_close(image_iou(a, b, 0), torch.tensor([[0.25, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(image_iou(a, b, 1), torch.tensor([[25 / 200, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError):
        image_iou(a, b, 2)
