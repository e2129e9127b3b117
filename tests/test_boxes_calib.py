"""Box conventions and exact LiDAR <-> camera <-> image conversions (bench.geometry)."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.geometry.boxes import bev_corners, box_corners, flip_y, limit_period, points_in_boxes, rotate_z
from bench.geometry.calib import (
    Calib,
    CalibError,
    boxes_camera_to_lidar,
    boxes_lidar_to_camera,
    boxes_to_image,
    observation_angle,
    read_calib,
)


def _rot(rx: float, ry: float, rz: float) -> torch.Tensor:
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    x = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    y = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    z = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    return z @ y @ x


@st.composite
def calibs(draw):
    """KITTI-like calibrations: LiDAR axes to camera axes, small rotations and offsets."""
    small = st.floats(-0.03, 0.03)
    axes = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    tr = torch.cat([axes @ _rot(draw(small), draw(small), draw(small)),
                    torch.tensor([[draw(small)], [draw(st.floats(-0.2, 0.0))], [draw(st.floats(-0.4, 0.0))]],
                                 dtype=torch.float64)], dim=1)
    f = draw(st.floats(600, 800))
    p2 = torch.tensor([[f, 0, 610.0, 45.0], [0, f, 173.0, 0.2], [0, 0, 1, 0.003]], dtype=torch.float64)
    return Calib(P2=p2, R0_rect=_rot(draw(small), draw(small), draw(small)), Tr_velo_to_cam=tr)


@st.composite
def lidar_boxes(draw, max_boxes: int = 8):
    n = draw(st.integers(1, max_boxes))
    f = lambda lo, hi: draw(st.lists(st.floats(lo, hi), min_size=n, max_size=n))
    cols = [f(2, 70), f(-40, 40), f(-3, 1), f(0.3, 12), f(0.3, 4), f(0.5, 4), f(-10, 10)]
    return torch.tensor(cols, dtype=torch.float64).T


def _yaw_close(a: torch.Tensor, b: torch.Tensor, atol: float) -> bool:
    return bool((limit_period(a - b).abs() <= atol).all())


# ----------------------------------------------------------------------------- round trips

@settings(max_examples=50, deadline=None)
@given(lidar_boxes(), calibs())
def test_lidar_camera_lidar_round_trip(boxes, calib):
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    back = boxes_camera_to_lidar(loc, dims, ry, calib)
    torch.testing.assert_close(back[:, :6], boxes[:, :6], atol=1e-6, rtol=0)
    assert _yaw_close(back[:, 6], boxes[:, 6], 1e-6)
    assert ((back[:, 6] >= -math.pi) & (back[:, 6] < math.pi)).all()
    assert ((ry >= -math.pi) & (ry < math.pi)).all()


@settings(max_examples=80, deadline=None)
@given(calibs(), st.lists(st.tuples(st.floats(-20, 20), st.floats(-2, 3), st.floats(2, 70), st.floats(-4, 4)),
                          min_size=1, max_size=8))
def test_camera_lidar_camera_round_trip(calib, rows):
    loc = torch.tensor([r[:3] for r in rows], dtype=torch.float64)
    ry = torch.tensor([r[3] for r in rows], dtype=torch.float64)
    dims = torch.tensor([[1.5, 1.7, 4.0]] * len(rows), dtype=torch.float64)
    loc2, dims2, ry2 = boxes_lidar_to_camera(boxes_camera_to_lidar(loc, dims, ry, calib), calib)
    torch.testing.assert_close(loc2, loc, atol=1e-6, rtol=0)
    torch.testing.assert_close(dims2, dims, atol=0, rtol=0)
    assert _yaw_close(ry2, ry, 1e-6)


@settings(max_examples=50, deadline=None)
@given(calibs(), st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 5)), min_size=1, max_size=16))
def test_point_transforms_invert(calib, rows):
    pts = torch.tensor(rows, dtype=torch.float64)
    torch.testing.assert_close(calib.rect_to_lidar(calib.lidar_to_rect(pts)), pts, atol=1e-9, rtol=0)


def test_float32_round_trip_is_float32_exact_enough():
    calib = Calib(P2=torch.eye(3, 4, dtype=torch.float64), R0_rect=torch.eye(3, dtype=torch.float64),
                  Tr_velo_to_cam=torch.tensor([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=torch.float64))
    boxes = torch.tensor([[20.0, 3.0, -0.8, 4.0, 1.7, 1.5, 0.3]])
    back = boxes_camera_to_lidar(*boxes_lidar_to_camera(boxes, calib), calib)
    assert back.dtype == torch.float32
    torch.testing.assert_close(back, boxes, atol=1e-6, rtol=0)


# ----------------------------------------------------------------------------- conventions

def test_heading_convention():
    """A box heading along LiDAR +x (yaw 0) has rotation_y = -pi/2 (KITTI: facing the camera's +z)."""
    calib = Calib(P2=torch.eye(3, 4, dtype=torch.float64), R0_rect=torch.eye(3, dtype=torch.float64),
                  Tr_velo_to_cam=torch.tensor([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=torch.float64))
    boxes = torch.tensor([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]],
                         dtype=torch.float64)
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    torch.testing.assert_close(ry, torch.tensor([-math.pi / 2, -math.pi], dtype=torch.float64))
    torch.testing.assert_close(dims[0], torch.tensor([1.5, 2.0, 4.0], dtype=torch.float64))
    # Bottom centre: LiDAR z - h/2 = -0.75 -> camera y (down) = +0.75; camera z = LiDAR x.
    torch.testing.assert_close(loc[0], torch.tensor([0.0, 0.75, 10.0], dtype=torch.float64))
    # The front face (+l/2 along the heading) of the yaw-0 box is at larger LiDAR x.
    corners = box_corners(boxes[:1])[0]
    assert corners[:, 0].max() == pytest.approx(12.0) and corners[:4, 2].max() == pytest.approx(-0.75)
    # alpha of an object straight ahead equals rotation_y.
    torch.testing.assert_close(observation_angle(loc, ry), ry)


def test_box_corners_and_bev_corners():
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 6.0, math.pi / 2]])
    c = box_corners(box)[0]
    # yaw pi/2: length runs along y. Corner 0 is front-left bottom: (+l/2 along heading, +w/2 left).
    torch.testing.assert_close(c[0], torch.tensor([0.0, 4.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(c.mean(0), box[0, :3])
    bev = bev_corners(box)[0]
    x, y = bev[:, 0], bev[:, 1]
    area = 0.5 * (x * y.roll(-1) - x.roll(-1) * y).sum()
    assert area.item() == pytest.approx(8.0)  # positive: counter-clockwise
    torch.testing.assert_close(bev, c[[0, 3, 2, 1], :2])  # the bottom face, re-ordered counter-clockwise


@settings(max_examples=60, deadline=None)
@given(lidar_boxes(max_boxes=4), st.integers(0, 2**31 - 1))
def test_points_in_boxes_matches_local_frame(boxes, seed):
    """Points made in a box's own frame (units of half extents, +-1.1) are inside iff |u| <= 1."""
    g = torch.Generator().manual_seed(seed)
    local = (torch.rand(4, 50, 3, generator=g, dtype=torch.float64) - 0.5) * 2.2
    k = torch.randint(0, len(boxes), (4,), generator=g)
    b = boxes[k]
    pts = (rotate_z(local * b[:, None, 3:6] / 2, b[:, 6]) + b[:, None, :3]).reshape(-1, 3)
    own = points_in_boxes(pts, boxes)[torch.arange(len(pts)), k.repeat_interleave(50)]
    expected = (local.abs() <= 1.0).all(-1).reshape(-1)
    clear = ((local.abs() - 1.0).abs() > 1e-6).all(-1).reshape(-1)  # away from faces (rounding decides)
    assert torch.equal(own[clear], expected[clear])


def test_flip_y_and_limit_period():
    b = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.5]])
    torch.testing.assert_close(flip_y(flip_y(b)), b)
    assert flip_y(b)[0, 1] == -2.0 and flip_y(b)[0, 6] == -0.5
    a = torch.linspace(-20, 20, 101)
    w = limit_period(a)
    assert ((w >= -math.pi) & (w < math.pi)).all()
    torch.testing.assert_close(torch.sin(w), torch.sin(a), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------- image projection

def test_boxes_to_image_hull_and_clip():
    calib = Calib(P2=torch.tensor([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]], dtype=torch.float64),
                  R0_rect=torch.eye(3, dtype=torch.float64),
                  Tr_velo_to_cam=torch.tensor([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], dtype=torch.float64))
    box = torch.tensor([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    img = boxes_to_image(box, calib, image_size=None)[0]
    # Nearest face at depth 9 spans +-1 m: u = 600 +- 700/9, v = 180 +- 700/9.
    torch.testing.assert_close(img, torch.tensor([600 - 700 / 9, 180 - 700 / 9, 600 + 700 / 9, 180 + 700 / 9],
                                                 dtype=torch.float64))
    far_left = torch.tensor([[10.0, 9.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    clipped = boxes_to_image(far_left, calib, image_size=(1242, 375))[0]
    assert clipped[0] == 0 and clipped[2] > 0
    assert boxes_to_image(torch.zeros((0, 7)), calib).shape == (0, 4)


# ----------------------------------------------------------------------------- calib files

def test_read_real_calib_and_text_round_trip(tmp_path, kitti_root):
    calib = read_calib(kitti_root / "training" / "calib" / "000134.txt")
    assert calib.P2.shape == (3, 4) and calib.P2.dtype == torch.float64
    assert calib.P2[0, 0].item() == pytest.approx(707.0493)
    assert calib.Tr_velo_to_cam[2, 3].item() == pytest.approx(-0.3321029)
    p = tmp_path / "c.txt"
    p.write_text(calib.to_text())
    again = read_calib(p)
    for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
        assert torch.equal(getattr(again, name), getattr(calib, name))
    # The LiDAR origin lies behind and above the rectified camera by the calib's offsets.
    origin = calib.lidar_to_rect(torch.zeros(1, 3, dtype=torch.float64))[0]
    assert origin[2].item() == pytest.approx(-0.33, abs=0.02) and abs(origin[1].item()) < 0.1


def test_calib_errors_name_file_line_and_key(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: " + " ".join(["0"] * 12) + "\n")
    with pytest.raises(CalibError, match=r"bad\.txt.*'P2' has 3 values, expected 12"):
        read_calib(p)
    p.write_text("P2: 1 2 x\n")
    with pytest.raises(CalibError, match=r"bad\.txt:1.*'P2'.*non-number"):
        read_calib(p)
    p.write_text("P2 1 2 3\n")
    with pytest.raises(CalibError, match=r"bad\.txt:1: expected"):
        read_calib(p)
    p.write_text("R0_rect: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(CalibError, match=r"bad\.txt: missing calibration key\(s\) P2, Tr_velo_to_cam"):
        read_calib(p)


@settings(max_examples=40, deadline=None)
@given(calibs())
def test_calib_text_round_trip(tmp_path_factory, calib):
    p = tmp_path_factory.mktemp("calib") / "c.txt"
    p.write_text(calib.to_text())
    back = read_calib(p)
    for name in ("P2", "R0_rect", "Tr_velo_to_cam"):  # written with 13 significant digits
        torch.testing.assert_close(getattr(back, name), getattr(calib, name), rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.text(alphabet=st.sampled_from(list("P2R0_rect:Tr 1.5e-x")), max_size=60), max_size=6))
def test_calib_parser_only_raises_calib_errors(tmp_path_factory, lines):
    p = tmp_path_factory.mktemp("fuzz") / "fuzz.txt"
    p.write_text("\n".join(lines))
    try:
        read_calib(p)
    except CalibError as err:
        assert str(err).startswith(str(p))


def _points_in_boxes_reference(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """The exact test on every (point, box) pair, the definition the two-phase version must match."""
    local = points[:, None, :3] - boxes[None, :, :3]
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    lx = local[..., 0] * c + local[..., 1] * s
    ly = -local[..., 0] * s + local[..., 1] * c
    half = boxes[None, :, 3:6] * 0.5
    return (lx.abs() <= half[..., 0]) & (ly.abs() <= half[..., 1]) & (local[..., 2].abs() <= half[..., 2])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 30), st.sampled_from([torch.float32, torch.float64]))
def test_points_in_boxes_equals_exact_test_on_all_pairs(seed, m, dtype):
    g = torch.Generator().manual_seed(seed)
    boxes = torch.cat([torch.rand(m, 3, generator=g) * 16 - 8, torch.rand(m, 3, generator=g) * 4 + 0.05,
                       torch.rand(m, 1, generator=g) * 20 - 10], dim=1).to(dtype)
    points = (torch.rand(2000, 4, generator=g) * 20 - 10).to(dtype)
    if m:  # points exactly on corners and faces, where the broad phase must not cut
        points[:8, :3] = box_corners(boxes[:1])[0]
        points[8, :3] = boxes[0, :3] + torch.tensor([0, 0, 0.5], dtype=dtype) * boxes[0, 5]
    got = points_in_boxes(points, boxes)
    assert got.shape == (2000, m) and torch.equal(got, _points_in_boxes_reference(points, boxes))
