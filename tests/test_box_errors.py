"""The box-error breakdown (bench.eval.box_errors): matched pairs, error signs and the 3D pass
rates with the vertical extent or the footprint made exact, on hand-made frames."""
from __future__ import annotations

import numpy as np
import pytest

from bench.data.types import KittiObjects
from bench.eval.box_errors import box_errors, format_response, format_table, main


def _objs(rows, names=None, score=None) -> KittiObjects:
    """rows of (x_cam, y_cam_bottom, z_cam, h, w, l, ry)."""
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    n = len(a)
    return KittiObjects(name=np.array(names or ["Car"] * n), truncated=np.zeros(n), occluded=np.zeros(n, dtype=np.int64),
                        alpha=np.zeros(n), bbox=np.tile([0.0, 0.0, 50.0, 50.0], (n, 1)), dimensions=a[:, 3:6],
                        location=a[:, 0:3], rotation_y=a[:, 6], score=None if score is None else np.asarray(score, float))


def test_vertical_error_alone_is_attributed_to_the_vertical_extent():
    # Car at 10 m: the detection is 0.4 m too low (camera y grows downward), otherwise exact.
    gt = [_objs([[0.0, 1.7, 10.0, 1.5, 1.6, 3.9, 0.0], [2.0, 1.7, 30.0, 1.5, 1.6, 3.9, 0.0]])]
    pred = [_objs([[0.0, 2.1, 10.0, 1.5, 1.6, 3.9, 0.0], [2.0, 1.7, 30.0, 1.5, 1.6, 3.9, np.pi]],
                  score=[0.9, 0.8])]
    rec = box_errors(gt, pred, "Car")
    allb = rec["bands"][0]
    assert allb["ground_truth"] == 2 and allb["matched"] == 2
    z10, _, z90 = allb["error_percentiles"]["z"]
    assert z10 == pytest.approx(-0.36, abs=1e-9) and z90 == pytest.approx(-0.04, abs=1e-9)   # of [-0.4, 0]
    # yaw turned by pi is the same footprint: wrapped to 0
    assert allb["error_percentiles"]["yaw"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert allb["pass_3d"] == 0.5                         # the low one fails 3D 0.7 (0.58)
    assert allb["pass_3d_if_vertical_exact"] == 1.0       # z, h exact: both pass
    assert allb["pass_3d_if_footprint_exact"] == 0.5      # the footprint was not the problem
    near, far = rec["bands"][1], rec["bands"][2]
    assert (near["matched"], far["matched"]) == (1, 1)


def test_unmatched_other_class_and_far_detections_are_left_out(tmp_path):
    gt = [_objs([[0.0, 1.7, 10.0, 1.5, 1.6, 3.9, 0.0], [5.0, 1.7, 50.0, 1.7, 0.6, 0.8, 0.0]],
                names=["Car", "Pedestrian"])]
    pred = [_objs([[3.0, 1.7, 10.0, 1.5, 1.6, 3.9, 0.0], [5.0, 1.7, 50.0, 1.7, 0.6, 0.8, 0.0]],
                  names=["Car", "Car"], score=[0.9, 0.9])]
    rec = box_errors(gt, pred, "Car")
    assert rec["bands"][0]["ground_truth"] == 1 and rec["bands"][0]["matched"] == 0
    assert "error_percentiles" not in rec["bands"][0]
    assert "| 0–" in format_table(rec)


def test_command_line_reads_label_folders(tmp_path, capsys):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt" / "000000.txt").write_text("Car 0 0 0 0 0 50 50 1.5 1.6 3.9 0 1.7 10 0\n")
    (tmp_path / "pred" / "000000.txt").write_text("Car 0 0 0 0 0 50 50 1.5 1.6 3.9 0.1 1.7 10 0 0.9\n")
    main([str(tmp_path / "gt"), str(tmp_path / "pred"), "--json", str(tmp_path / "e.json")])
    out = capsys.readouterr().out
    assert "+0.10" in out or "-0.10" in out
    assert (tmp_path / "e.json").exists()


def test_response_tells_a_learned_size_from_a_constant():
    # Five cars of heights 1.3 .. 1.7 m at 10 .. 30 m: the detections copy the height (slope 1)
    # but give every car the same length (slope 0) and half of each width difference (slope 0.5).
    h = np.array([1.3, 1.4, 1.5, 1.6, 1.7])
    w = np.array([1.5, 1.7, 1.6, 1.8, 1.4])
    l = np.array([3.5, 4.2, 3.9, 4.4, 3.7])
    z = 10.0 + 5.0 * np.arange(5)
    gt = [_objs(np.stack([np.zeros(5), np.full(5, 1.7), z, h, w, l, np.zeros(5)], 1))]
    pred = [_objs(np.stack([np.zeros(5), np.full(5, 1.7), z, h, 1.6 + 0.5 * (w - 1.6), np.full(5, 3.9),
                            np.zeros(5)], 1), score=[0.9] * 5)]
    r = box_errors(gt, pred, "Car")["bands"][0]["response"]
    assert r["h"]["slope"] == pytest.approx(1.0) and r["h"]["corr"] == pytest.approx(1.0)
    assert r["w"]["slope"] == pytest.approx(0.5) and r["w"]["corr"] == pytest.approx(1.0)
    assert r["l"]["slope"] == pytest.approx(0.0, abs=1e-9) and r["l"]["corr"] is None
    # z (the box centre, LiDAR frame) follows the height through the bottom kept on the road
    assert r["z"]["slope"] == pytest.approx(1.0)
    assert "1.00 / 1.00" in format_response(box_errors(gt, pred, "Car"))
