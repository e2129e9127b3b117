"""Pose extraction from detections: gating, association, heading ambiguity, bad input."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.pose.extract import (
    ExtractConfig,
    LeaderTracker,
    check_tau,
    global_to_local,
    local_to_global,
    resolve_heading,
    validate_detections,
)
from models.types import Detections

CLASSES = ["Car", "Pedestrian", "Cyclist"]


def _det(rows, scores, labels=None):
    b = torch.tensor(rows, dtype=torch.float32).reshape(-1, 7)
    labels = torch.zeros(len(b), dtype=torch.long) if labels is None else torch.tensor(labels)
    return Detections(b, torch.tensor(scores, dtype=torch.float32), labels)


@pytest.mark.parametrize("tau", [-0.1, 1.01, float("nan"), 2])
def test_tau_outside_unit_interval_fails(tau):
    with pytest.raises(ValueError, match="tau"):
        check_tau(tau)
    with pytest.raises(ValueError, match="tau"):
        ExtractConfig(tau=tau)


def test_nan_boxes_rejected_with_frame_index():
    det = _det([[5, 0, 0, 3.5, 1.6, 1.5, 0], [np.nan, 0, 0, 3.5, 1.6, 1.5, 0]], [0.9, 0.8])
    with pytest.raises(ValueError, match="frame 17"):
        validate_detections(det, 17)
    tracker = LeaderTracker(CLASSES)
    with pytest.raises(ValueError, match="frame 3"):
        tracker.step(det, np.zeros(3), 3)


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi - 1e-6),
       st.floats(-30, 30), st.floats(-30, 30), st.floats(-math.pi, math.pi - 1e-6))
def test_local_global_round_trip(x, y, yaw, ex, ey, eyaw):
    ego = np.array([ex, ey, eyaw])
    local = np.array([[x, y, yaw]])
    back = global_to_local(local_to_global(local, ego), ego)
    assert np.allclose(back[:, :2], local[:, :2], atol=1e-9)
    assert abs(((back[0, 2] - yaw + np.pi) % (2 * np.pi)) - np.pi) < 1e-9


def test_resolve_heading_picks_the_nearer_end():
    out = resolve_heading(np.array([0.1, np.pi - 0.1, -np.pi / 2 - 0.2, -np.pi / 2 + 0.2]), 0.0)
    assert np.allclose(out, [0.1, -0.1, np.pi / 2 - 0.2, -np.pi / 2 + 0.2], atol=1e-9)
    # around the +-pi seam
    assert np.allclose(resolve_heading(np.array([0.05]), np.pi - 0.02), [-np.pi + 0.05], atol=1e-9)


def test_associates_the_leader_not_distractors_and_gates_by_tau():
    tracker = LeaderTracker(CLASSES, ExtractConfig(tau=0.5, prior_local_xy=(8.0, 0.0)))
    ego = np.array([100.0, 50.0, 0.3])
    # leader 8 m ahead; a parked car at the side with a higher score; a pedestrian; a weak box
    det = _det([[8.0, 0.1, 0, 3.5, 1.6, 1.5, 0.0], [7.0, 4.5, 0, 4, 1.6, 1.5, 0.0],
                [8.0, 0.0, 0, 0.8, 0.6, 1.7, 0.0], [8.2, 0.0, 0, 3.5, 1.6, 1.5, 0.0]],
               [0.6, 0.95, 0.99, 0.2], [0, 0, 1, 0])
    res = tracker.step(det, ego, 0)
    assert res.det_index == 0 and res.status == "locked"
    assert np.allclose(res.meas_local, [8.0, 0.1, 0.0], atol=1e-5)
    # next frame the leader moved 0.3 m; a distractor appears 3 m to its side
    det2 = _det([[8.3, 3.1, 0, 3.5, 1.6, 1.5, 0.0], [8.3, 0.1, 0, 3.5, 1.6, 1.5, math.pi]], [0.9, 0.55])
    res2 = tracker.step(det2, ego, 1)
    assert res2.det_index == 1
    # heading of the box said backwards; the track's heading (forward) resolves it
    assert abs(res2.meas_local[2]) < 1e-5
    # below tau: nothing accepted, the track coasts
    res3 = tracker.step(_det([[8.6, 0.1, 0, 3.5, 1.6, 1.5, 0.0]], [0.49]), ego, 2)
    assert res3.det_index == -1 and res3.status == "coasting" and np.isfinite(res3.estimate).all()


def test_nothing_ahead_means_no_lock():
    tracker = LeaderTracker(CLASSES, ExtractConfig(acquire_radius_m=3.0))
    res = tracker.step(_det([[30.0, 10.0, 0, 3.5, 1.6, 1.5, 0]], [0.9]), np.zeros(3), 0)
    assert res.status == "none" and np.isnan(res.estimate).all()
    res = tracker.step(Detections.empty(), np.zeros(3), 1)
    assert res.status == "none"


def test_vehicle_class_must_exist():
    with pytest.raises(ValueError, match="Truck"):
        LeaderTracker(CLASSES, ExtractConfig(vehicle_class="Truck"))


def test_tau_track_keeps_a_weak_in_gate_leader_but_does_not_start_a_track_with_it():
    """Hysteresis: 0.45 does not start a track at tau=0.5, but continues one at tau_track=0.4;
    without tau_track the same box is dropped and the track coasts."""
    ego = np.zeros(3)
    strong = _det([[8.0, 0.0, 0, 3.5, 1.6, 1.5, 0.0]], [0.8])
    weak = _det([[8.3, 0.0, 0, 3.5, 1.6, 1.5, 0.0]], [0.45])
    fresh = LeaderTracker(CLASSES, ExtractConfig(tau=0.5, tau_track=0.4))
    assert fresh.step(weak, ego, 0).status == "none"          # 0.45 < tau: no track from it
    for tau_track, status in ((0.4, "locked"), (None, "coasting")):
        tracker = LeaderTracker(CLASSES, ExtractConfig(tau=0.5, tau_track=tau_track))
        assert tracker.step(strong, ego, 0).status == "locked"
        res = tracker.step(weak, ego, 1)
        assert res.status == status
        assert (res.det_index == 0) == (tau_track is not None)


def test_tau_track_above_tau_fails():
    with pytest.raises(ValueError, match="tau_track=0.6 is above tau=0.5"):
        ExtractConfig(tau=0.5, tau_track=0.6)
    with pytest.raises(ValueError, match="tau"):
        ExtractConfig(tau=0.5, tau_track=-1.0)
