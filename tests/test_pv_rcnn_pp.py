"""PV-RCNN++ (models/pv_rcnn_pp): VectorPool, SPC keypoints and the keypoint head against direct
loop references; the configs; a training step, prediction and an overfit of two tiny frames; the
OpenPCDet key mapping; one tiny training through the loop."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from bench import api
from bench.loop.checkpoint import load_weights
from models.build import build_detector, compose_model
from models.pointpillars.openpcdet import CheckpointMismatchError
from models.pv_rcnn_pp.detector import PVRCNNPlusPlus
from models.pv_rcnn_pp.keypoints import KeypointForegroundHead, Keypoints, bilinear_bev, points_near_rois, sector_fps
from models.pv_rcnn_pp.openpcdet import check_against, map_openpcdet_state_dict
from models.pv_rcnn_pp.vector_pool import (
    _smallest_per_centre,
    cube_neighbors,
    cube_pairs,
    local_interpolation,
    sub_voxel_centres,
    voxel_random_choice,
)
from models.two_stage.ops import farthest_point_sample
from models.types import FramePredictions

# One intra-op thread (conftest's ``one_thread``): these small tensors gain nothing from more, and on
# the shared 2-core machine two threads per process oversubscribe it (a step went from ~1 s to ~15 s).
pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = ["model.point_cloud_range=[0.0,-12.8,-3.0,25.6,12.8,1.0]"]
TINY = SMALL + ["model.num_keypoints=64", "model.detector.proposals.pre_nms_top_n_train=100",
                "model.detector.proposals.post_nms_top_n_train=24", "model.detector.proposals.pre_nms_top_n_test=60",
                "model.detector.proposals.post_nms_top_n_test=12", "model.detector.roi_head.target_sampler.roi_per_image=12"]


# -- VectorPool against loops ------------------------------------------------------------------------------
def _ref_local_interpolation(q, s, f, nv, radius):
    """OpenPCDet's two-step kernel, point by point: neighbours in the 2R cube, 3-NN per sub-voxel centre."""
    off = sub_voxel_centres(nv, radius)
    out = torch.zeros(len(q), len(off), f.shape[1] + 9)
    for i in range(len(q)):
        nb = [j for j in range(len(s)) if float((s[j] - q[i]).abs().max()) <= 2 * radius]
        if not nb:
            continue
        for t in range(len(off)):
            c = q[i] + off[t]
            d = sorted((float(((c - s[j]) ** 2).sum()), j) for j in nb)[:3]
            d += [d[0]] * (3 - len(d))
            w = torch.tensor([1 / (math.sqrt(x) + 1e-8) for x, _ in d])
            w = w / w.sum()
            out[i, t] = torch.cat([sum(w[k] * f[d[k][1]] for k in range(3)), torch.cat([c - s[j] for _, j in d])])
    return out


def _ref_voxel_random_choice(q, s, f, nv, radius):
    """OpenPCDet's vector_pool_kernel_stack with pooling_type 1: first point (index order) per sub-voxel."""
    nx, ny, nz = nv
    T = nx * ny * nz
    out = torch.zeros(len(q), T, 3 + f.shape[1])
    for i in range(len(q)):
        filled = set()
        for j in range(len(s)):
            loc = s[j] - q[i]
            if bool((loc.abs() > radius).any()):
                continue
            g = [math.floor((float(loc[a]) + radius) / (2 * radius / nv[a])) for a in range(3)]
            gi = min(max(g[0] * ny * nz + g[1] * nz + g[2], 0), T - 1)
            if gi not in filled:
                filled.add(gi)
                out[i, gi] = torch.cat([loc, f[j]])
    return out


def _cloud(n: int, seed: int, scale: float = 4.0) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed)) * scale


@pytest.mark.parametrize("radius", [0.15, 0.4])
def test_local_interpolation_matches_the_kernel_loop(radius):
    q, s = _cloud(30, 0), _cloud(300, 1)
    f = torch.randn(300, 4, generator=torch.Generator().manual_seed(2))
    got = local_interpolation(q, s, f, [3, 3, 3], radius)
    want = _ref_local_interpolation(q, s, f, [3, 3, 3], radius)
    assert got.shape == (30, 27, 13)
    assert torch.allclose(got, want, atol=1e-5)
    assert (got.abs().sum((1, 2)) == 0).any() == (want.abs().sum((1, 2)) == 0).any()


def test_voxel_random_choice_matches_the_kernel_loop():
    q, s = _cloud(40, 3), _cloud(250, 4)
    f = torch.randn(250, 5, generator=torch.Generator().manual_seed(5))
    got = voxel_random_choice(q, s, f, [3, 3, 3], 0.5)
    assert torch.equal(got, _ref_voxel_random_choice(q, s, f, [3, 3, 3], 0.5))
    assert (got.abs().sum(-1) > 0).any() and (got.abs().sum(-1) == 0).any()   # both filled and empty sub-voxels


def test_cube_neighbors_are_the_nearest_inside_the_cube():
    q, s = _cloud(25, 6), _cloud(400, 7)
    idx, valid = cube_neighbors(q, s, 0.5, max_neighbors=5)
    diff = s[None] - q[:, None]
    inside = (diff.abs() <= 0.5).all(-1)
    d2 = (diff ** 2).sum(-1).masked_fill(~inside, float("inf"))
    ref_d, ref_i = d2.topk(5, dim=1, largest=False)
    assert idx.shape == (25, 5)
    assert torch.equal(valid, torch.isfinite(ref_d))
    assert torch.equal(idx[valid], ref_i[valid])
    assert cube_neighbors(q, s[:0], 0.5)[0].shape == (25, 0)



def test_cube_pairs_in_runs_of_centres_equal_all_at_once():
    """A small candidate budget splits the centres into many runs (one centre at a time at
    budget 1); the pairs must not change, and must be every pair inside the cube."""
    q, s = _cloud(40, 8), _cloud(300, 9)
    whole = cube_pairs(q, s, 0.6)
    inside = ((s[None] - q[:, None]).abs() <= 0.6).all(-1)
    ref = torch.nonzero(inside, as_tuple=True)                  # by centre, then point index
    assert torch.equal(whole[0], ref[0]) and torch.equal(whole[1], ref[1]) and len(ref[0]) > 40
    for budget in (1, 50, 777):
        runs = cube_pairs(q, s, 0.6, budget=budget)
        assert torch.equal(runs[0], whole[0]) and torch.equal(runs[1], whole[1])
    for cells in (1, 3):                         # coarser or finer cells: the same pairs
        other = cube_pairs(q, s, 0.6, cells_per_cube=cells)
        assert torch.equal(other[0], whole[0]) and torch.equal(other[1], whole[1])
    qi, pj = cube_pairs(q, s, 0.6, by_point=False)   # by centre only: the same set
    assert bool((qi[1:] >= qi[:-1]).all())
    assert torch.equal(torch.sort(qi * len(s) + pj).values, whole[0] * len(s) + whole[1])


def test_cube_pairs_keeps_points_on_the_cube_faces():
    """Points exactly on a face (|d| == half) are inside, at every cell size, on a lattice where
    faces and cell boundaries coincide."""
    g = torch.arange(0, 4.01, 0.25)
    s = torch.cartesian_prod(g, g, g[:3])
    q = torch.tensor([[1.0, 1.0, 0.25], [2.0, 3.0, 0.0]])
    inside = ((s[None] - q[:, None]).abs() <= 0.5).all(-1)
    for cells in (1, 2, 3, 4):
        qi, pj = cube_pairs(q, s, 0.5, cells_per_cube=cells)
        assert torch.equal(torch.stack([qi, pj]), torch.stack(torch.nonzero(inside, as_tuple=True)))


def test_cube_neighbors_first_keeps_the_lowest_indices():
    """neighbor_order="first" is OpenPCDet's kernel: the first max_neighbors in storage order."""
    q, s = _cloud(25, 6), _cloud(400, 7)
    idx, valid = cube_neighbors(q, s, 0.5, max_neighbors=5, order="first")
    inside = ((s[None] - q[:, None]).abs() <= 0.5).all(-1)
    for i in range(len(q)):
        want = torch.nonzero(inside[i]).flatten()[:5]
        assert torch.equal(idx[i][valid[i]], want)
    assert (valid.sum(1) == 5).any() and (inside.sum(1) > 5).any()     # the cap binds somewhere
    with pytest.raises(ValueError, match="order='far'"):
        cube_neighbors(q, s, 0.5, order="far")


def _sorted_neighbors(q, s, half, k):
    """The old selection, spelled out: every in-cube pair by centre then index, stable-sorted by
    distance, then stably by centre; the first k of each centre."""
    qi, pj = torch.nonzero(((s[None] - q[:, None]).abs() <= half).all(-1), as_tuple=True)
    d2 = ((s[pj] - q[qi]) ** 2).sum(-1)
    by = torch.sort(d2, stable=True).indices
    by = by[torch.sort(qi[by], stable=True).indices]
    return [pj[by][qi[by] == i][:k].tolist() for i in range(len(q))]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cube_neighbors_nearest_breaks_ties_by_the_lower_index(dtype):
    """On a lattice many support points are equally far from a centre; the k kept (and their order)
    are those of a stable sort by distance, ties to the lower index, in float32 (the float-bits key)
    and float64 (the rank key) alike."""
    g = torch.arange(0, 3.0, 0.5, dtype=dtype)
    s = torch.cartesian_prod(g, g, g)[torch.randperm(216, generator=torch.Generator().manual_seed(3))]
    q = torch.tensor([[1.0, 1.0, 1.0], [0.5, 1.5, 1.0], [1.25, 0.75, 1.0], [9.0, 9.0, 9.0]], dtype=dtype)
    idx, valid = cube_neighbors(q, s, 0.75, max_neighbors=7)
    want = _sorted_neighbors(q, s, 0.75, 7)
    assert [idx[i][valid[i]].tolist() for i in range(len(q))] == want
    assert not valid[3].any() and (idx[3] == 0).all()                      # no neighbour: zeros
    d = ((s[idx[0]] - q[0]) ** 2).sum(-1)
    assert bool((d[:-1] == d[1:]).any())                                    # ties did occur


def test_smallest_per_centre_in_chunks_equals_one_table():
    qi = torch.tensor([0, 0, 0, 1, 3, 3, 3, 3, 4])
    key = torch.tensor([5, 1, 9, 4, 8, 2, 7, 3, 6])
    whole = _smallest_per_centre(qi, key, 6, 3)
    assert whole[0][0].tolist() == [1, 0, 2] and whole[0][3].tolist() == [5, 7, 6]
    assert whole[1].sum(1).tolist() == [3, 1, 0, 3, 1, 0]
    for budget in (1, 4, 9):
        part = _smallest_per_centre(qi, key, 6, 3, budget=budget)
        assert torch.equal(part[1], whole[1]) and torch.equal(part[0][part[1]], whole[0][whole[1]])


def test_local_interpolation_breaks_distance_ties_as_the_kernel():
    """On a lattice many neighbours are equally far from a sub-voxel centre; the kernel keeps the
    earlier one in its list (strict <), which with order "first" is the lower index. Exactly
    representable coordinates, so the ties are exact in both codes."""
    g = torch.arange(0, 2.5, 0.5)
    s = torch.cartesian_prod(g, g, g)                                   # 125 lattice points
    q = torch.tensor([[1.0, 1.0, 1.0], [0.5, 1.5, 1.0], [1.25, 0.75, 1.0]])
    f = torch.randn(len(s), 3, generator=torch.Generator().manual_seed(9))
    got = local_interpolation(q, s, f, [2, 2, 2], 0.5, max_neighbors=1000, neighbor_order="first")
    want = _ref_local_interpolation(q, s, f, [2, 2, 2], 0.5)
    assert torch.allclose(got, want, atol=1e-6)
    # ties did occur: some centre has its 1st and 2nd neighbours at the same distance
    offsets = want[..., f.shape[1]:].reshape(len(q), -1, 3, 3)
    d = (offsets ** 2).sum(-1)
    assert bool((d[..., 0] == d[..., 1]).any())


# -- keypoints ---------------------------------------------------------------------------------------------
def test_points_near_rois_and_sector_fps_follow_openpcdet():
    pts = torch.cat([(torch.rand(500, 3, generator=torch.Generator().manual_seed(8)) - 0.5) * 40,
                     torch.rand(500, 1)], 1)
    rois = torch.tensor([[5.0, 5.0, 0.0, 4.0, 2.0, 1.5, 0.0], [-8.0, 3.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    got = points_near_rois(pts, rois, 1.6)
    for i in range(len(pts)):
        d = (pts[i, :3] - rois[:, :3]).norm(dim=1)
        k = int(d.argmin())
        assert bool(got[i]) == bool(d[k] < (rois[k, 3:6] / 2).norm() + 1.6)
    idx = sector_fps(pts, 100, 6)
    sector = ((torch.atan2(pts[:, 1], pts[:, 0]) + math.pi) / (2 * math.pi / 6)).floor()
    want = []
    for k in range(6):
        members = torch.nonzero(sector == k).squeeze(1)
        take = min(len(members), math.ceil(len(members) / len(pts) * 100))
        want.append(members[farthest_point_sample(pts[members], take)])
    assert torch.equal(idx, torch.cat(want)) and 100 <= len(idx) <= 105


def test_bilinear_bev_is_openpcdets_interpolation():
    bev = torch.arange(2 * 4 * 5, dtype=torch.float32).view(2, 4, 5)
    x, y = torch.tensor([0.0, 1.5, 3.25, 4.0]), torch.tensor([0.0, 2.5, 1.75, 3.0])
    got = bilinear_bev(bev, x, y)
    for k in range(len(x)):
        x0, y0 = int(x[k]), int(y[k])
        x1, y1 = min(x0 + 1, 4), min(y0 + 1, 3)
        wa, wb = (x1 - x[k]) * (y1 - y[k]), (x1 - x[k]) * (y[k] - y0)
        wc, wd = (x[k] - x0) * (y1 - y[k]), (x[k] - x0) * (y[k] - y0)
        ref = bev[:, y0, x0] * wa + bev[:, y1, x0] * wb + bev[:, y0, x1] * wc + bev[:, y1, x1] * wd
        assert torch.allclose(got[k], ref)
    assert torch.allclose(got[0], bev[:, 0, 0]) and torch.allclose(got[1], bev[:, 2:4, 1:3].mean((1, 2)))


def test_keypoint_targets_foreground_ignore_band_background():
    head = KeypointForegroundHead(8, fc=(8,))
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    xyz = torch.tensor([[0.0, 0.0, 0.0], [2.05, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    kp = Keypoints(torch.tensor([0, 0, 0, 1]), xyz, torch.zeros(4, 8), torch.zeros(4, 8))
    labels = head.targets(kp, [box, box[:0]])
    assert labels.tolist() == [1, -1, 0, 0]
    logits = torch.tensor([3.0, 0.0, -3.0, -3.0], requires_grad=True)
    loss = head.loss(logits, labels)
    loss.backward()
    assert logits.grad[1] == 0 and loss > 0                       # the ignored keypoint has no loss


# -- configs and the detector ----------------------------------------------------------------------------------
def test_encoder_multi_scale_keeps_forward():
    det = build_detector(compose_model("pv_rcnn_pp_cpu", SMALL)).eval()
    pts = _frame(0)[0]
    with torch.no_grad():
        voxels = det.voxelizer([pts])
        bev, stages = det.encoder.forward_multi_scale(voxels)
        assert torch.equal(bev, det.encoder(voxels))
    assert list(stages) == ["x_conv1", "x_conv2", "x_conv3", "x_conv4"]
    assert [s.spatial_shape[1] for s in stages.values()] == [256, 128, 64, 32]


def test_kitti_config_has_openpcdets_numbers():
    cfg = compose_model("pv_rcnn_pp")
    assert list(cfg.voxel_size) == [0.05, 0.05, 0.1] and list(cfg.point_cloud_range) == [0, -40, -3, 70.4, 40, 1]
    det = build_detector(cfg)
    assert isinstance(det, PVRCNNPlusPlus) and det.encoder.out_channels == 256
    assert det.pfe.num_keypoints == 4096 and det.pfe.channels_before_fusion == 256 + 32 + 128 + 128
    assert det.pfe.out_channels == 90 and det.roi_pool.out_channels == 128 and det.roi_pool.grid_size == 6
    assert det.proposals.train_numbers == (9000, 512, 0.8) and det.proposals.test_numbers == (1024, 100, 0.7)
    assert det.roi_head.target_sampler.roi_per_image == 128
    assert det.roi_head.shared_fc_layer[0].weight.shape == (256, 128 * 216, 1)
    assert det.head.center_limit_range == [-75.2, -75.2, -2.0, 75.2, 75.2, 4.0]   # POST_CENTER_LIMIT_RANGE


def test_center_limit_range_drops_peaks_centred_outside():
    """OpenPCDet's POST_CENTER_LIMIT_RANGE: a decoded box whose centre z is outside [-2, 4] goes."""
    det = build_detector(compose_model("pv_rcnn_pp_cpu", SMALL))
    head = det.head
    torch.manual_seed(0)
    out = head(torch.randn(1, det.backbone.out_channels, head.grid.height, head.grid.width))
    z = torch.full_like(out.center_z, 0.0)
    z[..., : head.grid.height // 2, :] = 5.0                                  # half the map above z = 4
    out = out._replace(center_z=z)
    head.center_limit_range = None
    every = head.decode(out, 50)[0]
    head.center_limit_range = [-75.2, -75.2, -2.0, 75.2, 75.2, 4.0]
    kept = head.decode(out, 50)[0]
    high = every.boxes[:, 2] > 4.0
    assert high.any() and (~high).any()
    assert torch.equal(kept.boxes, every.boxes[~high]) and torch.equal(kept.scores, every.scores[~high])


def _frame(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A car-sized box of points on a ground carpet inside SMALL's range, and its label."""
    g = torch.Generator().manual_seed(seed)
    box = torch.tensor([[12.0 + 2 * seed, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3]])
    inside = (torch.rand(500, 3, generator=g) - 0.5) * box[0, 3:6]
    c, s = torch.cos(box[0, 6]), torch.sin(box[0, 6])
    obj = torch.stack([inside[:, 0] * c - inside[:, 1] * s, inside[:, 0] * s + inside[:, 1] * c, inside[:, 2]], 1) + box[0, :3]
    ground = torch.rand(800, 3, generator=g) * torch.tensor([25.6, 25.6, 0.1]) + torch.tensor([0.0, -12.8, -1.7])
    return torch.cat([torch.cat([obj, ground]), torch.rand(1300, 1, generator=g)], 1), box, torch.tensor([0])


def test_training_step_and_prediction_shapes():
    torch.manual_seed(0)
    det = build_detector(compose_model("pv_rcnn_pp_cpu", TINY))
    frames = [_frame(s) for s in (0, 1)]
    det.train()
    out = det.loss([f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames])
    assert {"loss", "loss_rpn", "loss_point", "loss_rcnn"} <= set(out) and torch.isfinite(out["loss"])
    assert torch.allclose(out["loss"], out["loss_rpn"] + out["loss_point"] + out["loss_rcnn"])
    out["loss"].backward()
    for part in (det.encoder, det.head, det.pfe, det.point_head, det.roi_pool, det.roi_head):
        assert sum(p.grad.abs().sum() for p in part.parameters() if p.grad is not None) > 0, type(part).__name__
    det.eval()
    preds, rois = det.predict_with_proposals([frames[0][0], torch.zeros(0, 4)])   # an empty cloud in the batch
    assert len(preds) == 2 and all(isinstance(p, FramePredictions) for p in preds)
    assert rois.boxes.shape == (2, 12, 7) and rois.valid.shape == (2, 12)
    assert len(preds[0].candidates.boxes) == int(rois.valid[0].sum()) and preds[0].detections.boxes.shape[1] == 7
    assert len(preds[1].detections.boxes) == 0 or preds[1].detections.scores.max() <= 1
    few, few_rois = det.predict_with_proposals([frames[0][0]], num_rois=5)   # refine only the first 5 RoIs
    assert few_rois.boxes.shape == (1, 5, 7) and len(few[0].detections.boxes) <= 5
    empty = det.predict([torch.zeros(0, 4)])                      # no voxel in the whole batch
    assert len(empty) == 1 and empty[0].detections.boxes.shape[1] == 7


def test_train_speed_options_run_the_rpn_in_bf16_and_refuse_the_sparse_encoder():
    """train.speed reaches PV-RCNN++'s RPN and center head (bf16 autocast, channels-last BEV map)
    in training only; the losses stay float32 and close to the float32 step's; asking for the
    sparse encoder in bf16 is an error naming the stages it can run."""
    import copy
    import math

    from bench.loop import train_speed as T

    torch.manual_seed(0)
    plain = build_detector(compose_model("pv_rcnn_pp_cpu", TINY + ["model.detector.roi_head.dropout=0.0"])).train()
    fast = copy.deepcopy(plain)
    frames = [_frame(s) for s in (0, 1)]
    args = ([f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames])
    assert T.apply(fast, T.SpeedOptions(("backbone", "head"), channels_last=True), "cpu").bf16_stages == ("backbone", "head")
    seen = {}
    fast.backbone.register_forward_hook(lambda m, i, o: seen.update(
        dtype=o.dtype, cl=i[0].is_contiguous(memory_format=torch.channels_last)))
    torch.manual_seed(1)
    lf = fast.loss(*args)
    torch.manual_seed(1)
    lp = plain.loss(*args)
    assert seen == {"dtype": torch.bfloat16, "cl": True}
    assert lf["loss"].dtype == torch.float32 and math.isfinite(float(lf["loss"].detach()))
    assert abs(float(lf["loss_rpn"].detach()) - float(lp["loss_rpn"].detach())) < 0.05 * float(lp["loss_rpn"].detach())
    lf["loss"].backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in fast.parameters())
    seen.clear()
    fast.eval()
    fast.predict([frames[0][0]])
    assert seen["dtype"] == torch.float32                          # eval is untouched
    with pytest.raises(ValueError, match=r"PVRCNNPlusPlus \(encoder SparseVoxelEncoder\) cannot run \['encoder'\] in bf16; its bf16 stages are \['backbone', 'head'\]"):
        T.apply(copy.deepcopy(plain), T.SpeedOptions(("encoder", "backbone")), "cpu")


def test_prepared_voxels_and_rulebook_train_the_same_step():
    """train.speed.prepare_in_loader reaches PV-RCNN++ (its sparse encoder is SECOND-lite's):
    the same losses and gradients, bit for bit, from inputs prepared ahead."""
    import copy

    torch.manual_seed(0)
    det = build_detector(compose_model("pv_rcnn_pp_cpu", TINY + ["model.detector.roi_head.dropout=0.0"])).train()
    frames = [_frame(s) for s in (0, 1)]
    args = ([f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames])
    voxels = det.preparer()(args[0])
    assert voxels.rulebook is not None and len(voxels.rulebook.calls) == 8
    grads = []
    for d, v in ((copy.deepcopy(det), None), (det, voxels)):
        torch.manual_seed(1)
        loss = d.loss(*args, voxels=v)["loss"]
        loss.backward()
        grads.append([loss.detach()] + [p.grad for p in d.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) and all(torch.equal(a, b) for a, b in zip(*grads))


def test_overfits_two_tiny_frames():
    torch.manual_seed(0)
    det = build_detector(compose_model("pv_rcnn_pp_cpu", TINY + ["model.detector.roi_head.dropout=0.0"]))
    frames = [_frame(s) for s in (0, 1)]
    args = ([f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames])
    opt = torch.optim.Adam(det.parameters(), lr=3e-3)
    det.train()
    history = []
    for _ in range(8):
        opt.zero_grad()
        out = det.loss(*args)
        out["loss"].backward()
        opt.step()
        history.append({k: float(out[k]) for k in ("loss", "loss_rpn", "loss_point", "loss_rcnn")})
    assert history[-1]["loss"] < 0.5 * history[0]["loss"], history
    assert history[-1]["loss_point"] < history[0]["loss_point"], history     # both second-stage parts learn too
    assert history[-1]["loss_rcnn"] < 0.7 * history[0]["loss_rcnn"], history


# -- OpenPCDet key mapping ---------------------------------------------------------------------------------------
def _bn(prefix: str, c: int) -> dict[str, tuple]:
    return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
            f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}


def _openpcdet_vector_pool_msg(prefix: str, c_in: int, reduced: int, extra: int, groups, msg: int) -> dict[str, tuple]:
    """Keys and shapes of pointnet2_stack_modules.VectorPoolAggregationModuleMSG, from its constructor:
    per group a grouped Conv1d ((reduced + extra) * T -> T * 32, groups=T), BN, then POST_MLPS."""
    keys: dict[str, tuple] = {}
    c_msg = 3
    for k, (t, posts) in enumerate(groups):
        p = f"{prefix}.layer_{k}"
        keys[f"{p}.separate_local_aggregation_layer.0.weight"] = (t * 32, reduced + extra, 1)
        keys.update(_bn(f"{p}.separate_local_aggregation_layer.1", t * 32))
        c = t * 32
        for j, w in enumerate(posts):
            keys[f"{p}.post_mlps.{3 * j}.weight"] = (w, c, 1)
            keys.update(_bn(f"{p}.post_mlps.{3 * j + 1}", w))
            c = w
        c_msg += c
    keys[f"{prefix}.msg_post_mlps.0.weight"] = (msg, c_msg, 1)
    keys.update(_bn(f"{prefix}.msg_post_mlps.1", msg))
    return keys


def _openpcdet_pv_rcnn_pp_keys(det: PVRCNNPlusPlus) -> dict[str, tuple]:
    """The KITTI PV-RCNN++ state-dict keys OpenPCDet's modules create (from their constructors in
    center_head.py, voxel_set_abstraction.py, pointnet2_modules.py, point_head_template.py,
    pvrcnn_head.py / roi_head_template.py). The sparse middle and the RPN keep OpenPCDet's layout
    below the prefix (shared with the PointPillars / SECOND mappings), so they are listed from ours."""
    keys = {"global_step": ()}
    for k, v in det.encoder.state_dict().items():
        keys[f"backbone_3d.{k}"] = tuple(v.shape)
    for k, v in det.backbone.state_dict().items():
        keys[f"backbone_2d.{k}"] = tuple(v.shape)
    keys["dense_head.shared_conv.0.weight"], keys["dense_head.shared_conv.0.bias"] = (64, 512, 3, 3), (64,)
    keys.update(_bn("dense_head.shared_conv.1", 64))
    for name, out in (("center", 2), ("center_z", 1), ("dim", 3), ("rot", 2), ("hm", 3)):
        p = f"dense_head.heads_list.0.{name}"
        keys[f"{p}.0.0.weight"], keys[f"{p}.0.0.bias"] = (64, 64, 3, 3), (64,)
        keys.update(_bn(f"{p}.0.1", 64))
        keys[f"{p}.1.weight"], keys[f"{p}.1.bias"] = (out, 64, 3, 3), (out,)
    keys.update(_openpcdet_vector_pool_msg("pfe.SA_rawpoints", 1, 1, 9, [(8, (32, 32)), (27, (32, 32))], 32))
    for i in range(2):
        keys.update(_openpcdet_vector_pool_msg(f"pfe.SA_layers.{i}", 64, 32, 9, [(27, (64, 64))] * 2, 128))
    keys["pfe.vsa_point_feature_fusion.0.weight"] = (90, 544)
    keys.update(_bn("pfe.vsa_point_feature_fusion.1", 90))
    keys["point_head.cls_layers.0.weight"], keys["point_head.cls_layers.3.weight"] = (256, 544), (256, 256)
    keys.update(_bn("point_head.cls_layers.1", 256)), keys.update(_bn("point_head.cls_layers.4", 256))
    keys["point_head.cls_layers.6.weight"], keys["point_head.cls_layers.6.bias"] = (1, 256), (1,)
    keys.update(_openpcdet_vector_pool_msg("roi_head.roi_grid_pool_layer", 90, 30, 3, [(27, (64, 64))] * 2, 128))
    # SHARED_FC: Conv1d, BN, ReLU, Dropout (between layers), Conv1d, BN, ReLU
    keys["roi_head.shared_fc_layer.0.weight"], keys["roi_head.shared_fc_layer.4.weight"] = (256, 216 * 128, 1), (256, 256, 1)
    keys.update(_bn("roi_head.shared_fc_layer.1", 256)), keys.update(_bn("roi_head.shared_fc_layer.5", 256))
    # make_fc_layers: Conv1d, BN, ReLU, Dropout (after the first), Conv1d, BN, ReLU, Conv1d(bias)
    for name, out in (("cls_layers", 1), ("reg_layers", 7)):
        p = f"roi_head.{name}"
        keys[f"{p}.0.weight"], keys[f"{p}.4.weight"] = (256, 256, 1), (256, 256, 1)
        keys.update(_bn(f"{p}.1", 256)), keys.update(_bn(f"{p}.5", 256))
        keys[f"{p}.7.weight"], keys[f"{p}.7.bias"] = (out, 256, 1), (out,)
    return keys


def test_openpcdet_key_mapping_covers_every_key_with_its_shape(tmp_path):
    det = build_detector(compose_model("pv_rcnn_pp"))
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(shape, generator=g) if shape else torch.tensor(7)
             for k, shape in _openpcdet_pv_rcnn_pp_keys(det).items()}
    mapped, unknown = map_openpcdet_state_dict(state)
    assert unknown == []
    check_against(det, mapped, unknown)                                   # no missing / extra / mis-shaped key
    det.load_state_dict(mapped, strict=True)
    assert torch.equal(det.head.hm[3].weight, state["dense_head.heads_list.0.hm.1.weight"])
    assert torch.equal(det.pfe.sa_layers["x_conv4"].layer_1.post_mlps[0].weight,
                       state["pfe.SA_layers.1.layer_1.post_mlps.0.weight"])
    ckpt = tmp_path / "openpcdet.pth"                                    # an OpenPCDet checkpoint file
    torch.save({"model_state": state, "epoch": 1}, ckpt)
    fresh = build_detector(compose_model("pv_rcnn_pp"))
    assert load_weights(fresh, ckpt).endswith("(OpenPCDet)")
    assert torch.equal(fresh.roi_head.reg_layers[7].weight, state["roi_head.reg_layers.7.weight"])
    state["roi_head.extra.weight"] = torch.zeros(1)
    state["pfe.vsa_point_feature_fusion.0.weight"] = torch.zeros(90, 543)
    mapped, unknown = map_openpcdet_state_dict(state)
    with pytest.raises(CheckpointMismatchError, match=r"roi_head\.extra\.weight.*pfe\.fusion\.0\.weight: checkpoint \(90, 543\)"):
        check_against(det, mapped, unknown)


# -- through the loop ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_trains_through_the_loop(tmp_path):
    run = api.train(["model=pv_rcnn_pp_cpu", "train=smoke", "dataset=synth_tiny", f"data_dir={tmp_path / 'data'}",
                     f"results_dir={tmp_path / 'results'}", "threads=1", "train.epochs=1",
                     "run_name=pv_rcnn_pp_tiny",
                     "train.max_batches_per_epoch=2", "eval.max_frames=2", "eval.bootstrap=0",
                     *TINY])
    assert run.status == "completed", run.record.get("error")
    rec = run.record
    assert len(rec["train"]["loss_history"]) == 1 and rec["train"]["loss_history"][0] > 0
    assert set(rec["ap"]["Car"]["3d"]["R40"]) == {"easy", "moderate", "hard"}
    assert rec["speed"]["latency_ms"]["median"] > 0 and "roi_stage" in rec["speed"]["stages_ms"]
    assert "rois" in rec["recall"] and "pre_nms" in rec["recall"]        # recall against the number of RoIs
    few = api.evaluate_checkpoint(run.checkpoint, num_rois=3, max_frames=2)   # AP when only 3 RoIs are refined
    assert few["num_rois"] == 3 and Path(few["run_dir"], "eval_fp32_rois3", "eval.json").is_file()
    assert set(few["ap"]["Car"]["3d"]["R40"]) == {"easy", "moderate", "hard"}


def test_limit_rois_sets_the_test_count_and_refuses_a_one_stage_detector():
    det = build_detector(compose_model("pv_rcnn_pp_cpu", TINY)).eval()
    api.limit_rois(det, 4, "pv_rcnn_pp_cpu")
    preds, rois = det.predict_with_proposals([_frame(0)[0]])
    assert rois.boxes.shape == (1, 4, 7) and len(preds[0].detections.boxes) <= 4
    api.limit_rois(det, 100, "pv_rcnn_pp_cpu")                     # more than pre-NMS top-N: NMS sees as many
    assert det.proposals.test_numbers[:2] == (100, 100)
    with pytest.raises(ValueError, match="'pointpillars_cpu' has no proposal layer"):
        api.limit_rois(build_detector(compose_model("pointpillars_cpu")), 10, "pointpillars_cpu")
