"""KITTI reader/writer: real frames, difficulty levels, prediction writing, bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.data import kitti
from bench.data.types import CLASS_NAMES, KittiObjects
from bench.geometry.boxes import points_in_boxes
from bench.geometry.calib import CalibError
from models.types import Detections


@pytest.fixture(scope="module")
def frame134(kitti_root: Path):
    val = kitti_root / "training"
    return (kitti.read_points(val / "velodyne_reduced" / "000134.bin"),
            kitti.read_label(val / "label_2" / "000134.txt"),
            kitti.read_calib(val / "calib" / "000134.txt"))


# ----------------------------------------------------------------------------- real frames

def test_real_frame_counts(frame134):
    points, objs, _ = frame134
    assert points.shape == (19097, 4) and points.dtype == np.float32
    assert np.isfinite(points).all()
    assert len(objs) == 17
    names, counts = np.unique(objs.name, return_counts=True)
    assert dict(zip(names.tolist(), counts.tolist())) == {"Car": 3, "Cyclist": 5, "Pedestrian": 7, "DontCare": 2}
    assert objs.score is None
    # First line, field by field.
    assert objs.name[0] == "Car" and objs.occluded[0] == 0 and objs.truncated[0] == 0.0
    np.testing.assert_allclose(objs.bbox[0], [333.28, 177.65, 489.60, 277.55])
    np.testing.assert_allclose(objs.dimensions[0], [1.50, 1.78, 3.69])
    np.testing.assert_allclose(objs.location[0], [-3.29, 1.46, 12.65])
    assert objs.rotation_y[0] == pytest.approx(-1.57) and objs.alpha[0] == pytest.approx(-1.33)


def test_real_boxes_hold_their_points(frame134):
    points, objs, calib = frame134
    boxes, labels = kitti.kitti_to_lidar(objs, calib, CLASS_NAMES)
    assert boxes.shape == (15, 7) and labels.tolist().count(0) == 3
    inside = points_in_boxes(torch.from_numpy(points), boxes).sum(dim=0)
    assert (inside >= 3).all(), f"boxes with too few points: {inside.tolist()}"
    # Box centres sit above the ground and in front of the car (the scan's z of ground ~ -1.7 m).
    assert (boxes[:, 0] > 0).all() and (boxes[:, 2] > -1.5).all() and (boxes[:, 2] < 0.5).all()


def test_real_test_split_has_no_labels(kitti_root):
    assert kitti.read_split(kitti_root, "test") == ["000002"]
    paths = kitti.frame_paths(kitti_root, "test", "000002", "velodyne_reduced")
    assert "label" not in paths and paths["points"].is_file() and paths["calib"].is_file()
    assert kitti.read_points(paths["points"]).shape[1] == 4


# ----------------------------------------------------------------------------- difficulty

def _objs(height, occluded, truncated, names=None) -> KittiObjects:
    k = len(height)
    bbox = np.stack([np.zeros(k), np.full(k, 100.0), np.full(k, 50.0), 100.0 + np.asarray(height)], 1)
    return KittiObjects(np.asarray(names or ["Car"] * k), np.asarray(truncated, float), np.asarray(occluded),
                        np.zeros(k), bbox, np.ones((k, 3)), np.ones((k, 3)), np.zeros(k))


def test_difficulty_thresholds():
    objs = _objs([40, 39.99, 25, 24.99, 60, 60, 60, 60, 60, 60, 60],
                 [0, 0, 1, 0, 1, 2, 3, 0, 0, 0, 0],
                 [0, 0, 0, 0, 0, 0, 0, 0.15, 0.30, 0.50, 0.51])
    assert kitti.difficulty_levels(objs).tolist() == [0, 1, 1, -1, 1, 2, -1, 0, 1, 2, -1]
    dc = _objs([60], [0], [0], names=["DontCare"])
    assert kitti.difficulty_levels(dc).tolist() == [-1]


@given(st.lists(st.tuples(st.floats(0, 100), st.integers(-1, 3), st.floats(-1, 1)), min_size=1, max_size=20))
def test_difficulty_matches_cumulative_definition(rows):
    h, o, t = map(list, zip(*rows))
    got = kitti.difficulty_levels(_objs(h, o, t))
    for g, hi, oi, ti in zip(got, h, o, t):
        admitted = [lvl for lvl in range(3) if hi >= kitti.MIN_HEIGHT[lvl] and oi <= kitti.MAX_OCCLUSION[lvl]
                    and ti <= kitti.MAX_TRUNCATION[lvl]]
        assert g == (min(admitted) if admitted else -1)
        # Cumulative: admitted at a level means admitted at every harder one.
        assert admitted == list(range(admitted[0], 3)) if admitted else True


# ----------------------------------------------------------------------------- writer

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@st.composite
def kitti_objects(draw, with_score: bool):
    k = draw(st.integers(0, 6))
    # Sizes are non-negative: a negative one is a broken label (tested in test_bad_input_catalogue).
    arr = lambda *shape: np.array(draw(st.lists(finite, min_size=int(np.prod(shape)), max_size=int(np.prod(shape)))),
                                  dtype=np.float64).reshape(shape)
    names = draw(st.lists(st.sampled_from(["Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "DontCare",
                                           "Misc"]), min_size=k, max_size=k))
    return KittiObjects(np.array(names, dtype="<U16"), arr(k), np.array(draw(st.lists(st.integers(-1, 3), min_size=k,
                                                                                       max_size=k)), dtype=np.int64),
                        arr(k), arr(k, 4), np.abs(arr(k, 3)), arr(k, 3), arr(k), arr(k) if with_score else None)


@settings(max_examples=60, deadline=None)
@given(kitti_objects(with_score=False) | kitti_objects(with_score=True))
def test_label_text_round_trip(objs):
    back = kitti.parse_label_text(kitti.format_label_text(objs))
    assert len(back) == len(objs)
    assert back.name.tolist() == objs.name.tolist()
    assert np.array_equal(back.occluded, objs.occluded)
    for f in ("truncated", "alpha", "bbox", "dimensions", "location", "rotation_y"):
        np.testing.assert_allclose(getattr(back, f), getattr(objs, f), atol=1e-6, rtol=0)
    if objs.score is None or len(objs) == 0:
        assert back.score is None or len(back) == 0
    else:
        np.testing.assert_allclose(back.score, objs.score, atol=1e-6, rtol=0)


def test_write_label_is_devkit_readable(tmp_path):
    objs = _objs([50, 30], [0, 1], [0.0, 0.2])
    objs.score = np.array([0.9, 0.123456789])
    path = tmp_path / "000007.txt"
    kitti.write_label(path, objs)
    lines = path.read_text().splitlines()
    assert len(lines) == 2
    for line in lines:  # the devkit's fscanf: "%s %lf %d %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf"
        f = line.split()
        assert len(f) == 16 and f[0] == "Car" and f[2].lstrip("-").isdigit()
        [float(v) for v in f[1:]]
    assert lines[1].split()[-1] == "0.123457"
    assert not list(tmp_path.glob(".*tmp*")), "temporary file left behind"


def test_write_label_rejects_non_finite(tmp_path):
    objs = _objs([50], [0], [0.0])
    objs.location[0, 2] = np.nan
    with pytest.raises(kitti.KittiFormatError, match="non-finite"):
        kitti.write_label(tmp_path / "x.txt", objs)


def test_detections_to_kitti_inverts_kitti_to_lidar(frame134, tmp_path):
    _, objs, calib = frame134
    boxes, labels = kitti.kitti_to_lidar(objs, calib, CLASS_NAMES)
    scores = torch.linspace(0.9, 0.1, len(boxes))
    pred = kitti.detections_to_kitti(Detections(boxes, scores, labels), CLASS_NAMES, calib)
    gt = kitti.select(objs, np.isin(objs.name, CLASS_NAMES))
    assert pred.name.tolist() == gt.name.tolist()
    # boxes are float32, so 1e-5 m / rad here; the float64 round trip is tested to 1e-6 elsewhere.
    np.testing.assert_allclose(pred.location, gt.location, atol=1e-5)
    np.testing.assert_allclose(pred.dimensions, gt.dimensions, atol=1e-5)
    np.testing.assert_allclose(pred.rotation_y, gt.rotation_y, atol=1e-5)
    np.testing.assert_allclose(pred.alpha, gt.alpha, atol=0.03)  # annotators' alpha is rounded/approximate
    np.testing.assert_allclose(pred.score, scores.numpy(), atol=1e-7)
    # The hull of the projected 3D box contains each annotated 2D box (annotators draw the tight
    # box of the visible object, so pedestrians' 2D boxes are narrower than the 3D hull)...
    from bench.geometry.iou import image_iou
    pb, gb = torch.from_numpy(pred.bbox), torch.from_numpy(gt.bbox)
    covered = image_iou(pb, gb, criterion=1).diagonal()
    assert (covered > 0.99).all(), covered
    # ... and for rigid, untruncated cars the two agree closely.
    cars = torch.from_numpy((gt.name == "Car") & (gt.truncated == 0))
    assert (image_iou(pb[cars], gb[cars]).diagonal() > 0.95).all()
    kitti.write_label(tmp_path / "000134.txt", pred)
    back = kitti.read_label(tmp_path / "000134.txt")
    np.testing.assert_allclose(back.location, pred.location, atol=1e-6)


def test_empty_detections_write_an_empty_file(tmp_path):
    from kitti_toy import toy_calib

    pred = kitti.detections_to_kitti(Detections.empty(), CLASS_NAMES, toy_calib())
    assert len(pred) == 0 and pred.score is not None
    kitti.write_label(tmp_path / "000001.txt", pred)
    assert (tmp_path / "000001.txt").read_text() == ""
    assert len(kitti.read_label(tmp_path / "000001.txt")) == 0


# ----------------------------------------------------------------------------- bad input

def test_bin_size_not_multiple_of_16(tmp_path):
    p = tmp_path / "000000.bin"
    p.write_bytes(np.zeros(9, np.float32).tobytes())  # 36 bytes
    with pytest.raises(kitti.KittiFormatError, match=r"000000\.bin.*36 bytes"):
        kitti.read_points(p)


def test_empty_bin_is_zero_points(tmp_path):
    p = tmp_path / "000000.bin"
    p.write_bytes(b"")
    assert kitti.read_points(p).shape == (0, 4)


GOOD = "Car 0.00 0 -1.33 333.28 177.65 489.60 277.55 1.50 1.78 3.69 -3.29 1.46 12.65 -1.57"


@pytest.mark.parametrize("bad, pattern", [
    ("Car 0.00 0 -1.33 333.28", r"lab\.txt:2: expected 15 fields.*got 5"),
    (GOOD.replace("12.65", "twelve"), r"lab\.txt:2: non-number 'twelve'"),
    (GOOD.replace(" 0 -1.33", " 0.5 -1.33"), r"lab\.txt:2: occluded must be an integer"),
    (GOOD.replace("12.65", "nan"), r"lab\.txt:2: non-finite"),
    (GOOD + " 0.5", r"lab\.txt:2: 16 fields where earlier lines have 15"),
])
def test_bad_label_lines_name_file_and_line(tmp_path, bad, pattern):
    p = tmp_path / "lab.txt"
    p.write_text(GOOD + "\n" + bad + "\n")
    with pytest.raises(kitti.KittiFormatError, match=pattern):
        kitti.read_label(p)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.text(alphabet=st.sampled_from(list("Car 0.5-e\tx")), max_size=90), max_size=4))
def test_label_parser_only_raises_format_errors(lines):
    try:
        objs = kitti.parse_label_text("\n".join(lines), "fuzz.txt")
    except kitti.KittiFormatError as err:
        assert str(err).startswith("fuzz.txt:")
    else:
        assert len(objs) == sum(1 for line in lines if line.split())


@pytest.mark.parametrize("key", ["P2", "R0_rect", "Tr_velo_to_cam"])
def test_calib_missing_key_names_file_and_key(tmp_path, key, kitti_root):
    text = (kitti_root / "training" / "calib" / "000134.txt").read_text()
    p = tmp_path / "000134.txt"
    p.write_text("\n".join(line for line in text.splitlines() if not line.startswith(key + ":")) + "\n")
    with pytest.raises(CalibError, match=rf"000134\.txt.*missing.*{key}"):
        kitti.read_calib(p)


def test_split_entry_with_two_tokens(tmp_path):
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "val.txt").write_text("000001\n000002 000003\n")
    with pytest.raises(kitti.KittiFormatError, match=r"val\.txt:2"):
        kitti.read_split(tmp_path, "val")


def test_missing_split_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"ImageSets/train\.txt"):
        kitti.read_split(tmp_path, "train")


# ----------------------------------------------------------------------------- images and FOV

def test_image_size_from_png_header(tmp_path, kitti_root):
    assert kitti.read_image_size(kitti_root / "training" / "image_2" / "000134.png") == (1224, 370)  # not the usual 1242 x 375
    assert kitti.read_image_size(tmp_path / "missing.png") == kitti.DEFAULT_IMAGE_SIZE
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"GIF89a" + b"\0" * 30)
    with pytest.raises(kitti.KittiFormatError, match=r"bad\.png: not a PNG"):
        kitti.read_image_size(bad)


def test_fov_mask_on_reduced_cloud(frame134):
    """velodyne_reduced is KITTI's own camera-FOV crop, so almost every point passes our FOV test,
    while points behind the car or far to the side do not."""
    points, _, calib = frame134
    pts = torch.from_numpy(points)
    inside = kitti.fov_mask(pts, calib, (1224, 370))
    assert inside.float().mean() > 0.97
    behind = pts.clone()
    behind[:, 0] = -behind[:, 0]
    assert not kitti.fov_mask(behind, calib, (1224, 370)).any()
