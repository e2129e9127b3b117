"""The harness's PV-RCNN++ against OpenPCDet's own modules, same random weights, one KITTI frame.

    python results/openpcdet_equivalence/compare_pv_rcnn_pp.py --openpcdet /path/to/OpenPCDet \\
        [--neighbor-order first|nearest] [--out results/openpcdet_equivalence/pv_rcnn_pp_000134.json]

OpenPCDet runs from its Python sources on the CPU (openpcdet_cpu.py): its CUDA kernels are the
CPU versions of cuda_standins.py and its rotated NMS (``iou3d_nms_cuda.nms_gpu``) a greedy loop
over OpenCV's rotated-rectangle intersection. Ours is ``models.pv_rcnn_pp.load_openpcdet`` of
OpenPCDet's state dict (random weights, BatchNorm statistics drawn away from 0 / 1). Both get
OpenPCDet's test-time input: the points cropped to the range, voxelized by spconv's PointToVoxel
(OpenPCDet's VoxelGeneratorWrapper) for OpenPCDet, by our voxelizer for ours.

Random weights place the first stage's peaks anywhere, mostly on empty cells whose heatmap
logits all tie, saturate float32's sigmoid where they are large (calibrated BatchNorm statistics
give logits of 13-18) and give boxes of 10^9 m (log-sizes of 20-37). So both first stages' raw
maps get the same elementwise steering in a hook before decoding: hm * 0.25 + log(1 + voxels
under the cell) + a 1e-3 uniform jitter (seed 1) - 5, and center, center_z, dim * 0.05
(--logit-scale, --logit-shift, --box-scale), so that the RoIs sit where the points are with
untied scores and sane sizes. The raw maps are compared before it. Our proposal layer is set to what OpenPCDet's
run does with a CenterHead first stage (the top 500 peaks, score >= 0.01, NMS 0.7, <= 500 RoIs).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parents[1])]
import cuda_standins  # noqa: E402
from openpcdet_cpu import build_pv_rcnn_plusplus  # noqa: E402


def bev_iou_cv2(a, b) -> float:
    ra = ((float(a[0]), float(a[1])), (float(a[3]), float(a[4])), math.degrees(float(a[6])))
    rb = ((float(b[0]), float(b[1])), (float(b[3]), float(b[4])), math.degrees(float(b[6])))
    kind, poly = cv2.rotatedRectangleIntersection(ra, rb)
    inter = 0.0 if kind == cv2.INTERSECT_NONE else float(cv2.contourArea(cv2.convexHull(poly)))
    return inter / max(float(a[3] * a[4] + b[3] * b[4]) - inter, 1e-8)


def nms_gpu_cpu(boxes, keep, thresh) -> int:
    """``iou3d_nms_cuda.nms_gpu``'s contract: boxes sorted by score, a box is dropped when its BEV
    IoU with a kept one is > thresh; fills ``keep``, returns the count."""
    kept: list[int] = []
    for i in range(len(boxes)):
        if all(bev_iou_cv2(boxes[j], boxes[i]) <= thresh for j in kept):
            kept.append(i)
    keep[:len(kept)] = torch.tensor(kept, dtype=torch.long)
    return len(kept)


def diff(a, b) -> dict:
    a, b = a.detach().double(), b.detach().double()
    if a.shape != b.shape:
        return {"shapes": [list(a.shape), list(b.shape)]}
    err = float((a - b).abs().max()) if a.numel() else 0.0
    scale = float(b.abs().max()) if b.numel() else 0.0
    return {"max_abs": err, "scale": scale, "max_rel": err / max(scale, 1e-12)}


def by_coords(coords, feats):
    c = coords.long()
    order = torch.argsort(((c[:, 0] * 4096 + c[:, 1]) * 4096 + c[:, 2]) * 4096 + c[:, 3])
    return c[order], feats[order]


def canonical(boxes, scores):
    """Rows sorted by (score, x, y): equal-scored rows in either order compare equal."""
    key = np.stack([scores.double().numpy(), boxes[:, 0].double().numpy(), boxes[:, 1].double().numpy()])
    order = np.lexsort(key[::-1])
    return boxes[order], scores[order]


def _batchnorms(model: torch.nn.Module) -> list:
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


def calibrate_batchnorm(ours, cloud: torch.Tensor) -> None:
    """Random BatchNorm affine parameters, and running statistics measured on the frame itself.

    With freshly initialised statistics (mean 0, var 1) the random network's activations shrink
    layer by layer until its output hardly depends on its input, and equal outputs would prove
    little. So every BatchNorm's statistics are the frame's own (one forward with the BatchNorms
    in training mode, a cumulative average), and the weights then loaded into both models; they
    are weights like any other, so which model measured them does not matter.
    """
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for m in _batchnorms(ours):
            m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
            m.bias.copy_(0.4 * torch.rand(m.bias.shape, generator=g) - 0.2)
            m.reset_running_stats()
            m.momentum = None
            m.train()
        first = ours.first_stage([cloud])
        ours.second_stage([cloud], first, ours.propose(first))
    for m in _batchnorms(ours):
        m.eval()


def copy_into_openpcdet(ours, theirs) -> None:
    """Our state dict back into OpenPCDet's module, key by key through the same mapping."""
    from models.pv_rcnn_pp.openpcdet import map_openpcdet_state_dict
    their_state = theirs.state_dict()
    names, _ = map_openpcdet_state_dict({k: k for k in their_state})     # ours -> OpenPCDet's key
    with torch.no_grad():
        for ours_key, value in ours.state_dict().items():
            their_state[names[ours_key]].copy_(value)


def voxelize_as_openpcdet(points: np.ndarray, cfg) -> dict:
    """OpenPCDet's test-time data pipeline for one frame: range crop, PointToVoxel, a batch of 1."""
    from spconv.pytorch.utils import PointToVoxel
    dc = cfg.DATA_CONFIG
    pcr = np.array(dc.POINT_CLOUD_RANGE, np.float32)
    keep = (points[:, 0] >= pcr[0]) & (points[:, 0] <= pcr[3]) & (points[:, 1] >= pcr[1]) & (points[:, 1] <= pcr[4])
    pts = points[keep]
    vox = next(p for p in dc.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels")
    gen = PointToVoxel(vsize_xyz=list(vox.VOXEL_SIZE), coors_range_xyz=list(pcr), num_point_features=4,
                       max_num_points_per_voxel=vox.MAX_POINTS_PER_VOXEL,
                       max_num_voxels=vox.MAX_NUMBER_OF_VOXELS["test"], device=torch.device("cpu"))
    v, c, n = gen(torch.from_numpy(pts))
    return {"batch_size": 1, "voxels": v, "voxel_num_points": n,
            "voxel_coords": torch.cat([torch.zeros(len(c), 1, dtype=c.dtype), c], 1),
            "points": torch.cat([torch.zeros(len(pts), 1), torch.from_numpy(pts)], 1)}


def heatmap_offset(batch: dict, shape: tuple) -> torch.Tensor:
    """log(1 + voxels under each stride-8 cell) + a 1e-3 jitter: the same for both (see the doc)."""
    occ = torch.zeros(shape[2], shape[3])
    c = batch["voxel_coords"].long()
    occ.index_put_((c[:, 2] // 8, c[:, 3] // 8), torch.ones(len(c)), accumulate=True)
    return torch.log1p(occ)[None, None] + 1e-3 * torch.rand(shape, generator=torch.Generator().manual_seed(1))


def compare(args) -> dict:
    torch.manual_seed(0)                 # OpenPCDet's random initial weights: the same every run
    theirs, cfg = build_pv_rcnn_plusplus(args.openpcdet)
    import pcdet.ops.iou3d_nms.iou3d_nms_utils as iou3d_nms_utils
    import pcdet.ops.pointnet2.pointnet2_stack.pointnet2_utils as pointnet2_utils

    from models.pv_rcnn_pp.openpcdet import load_openpcdet
    from models.two_stage.proposals import ProposalLayer
    cuda_standins.install(pointnet2_utils.pointnet2)
    iou3d_nms_utils.iou3d_nms_cuda.nms_gpu = nms_gpu_cpu

    theirs.eval()
    ours = load_openpcdet({k: v.clone() for k, v in theirs.state_dict().items()},
                          overrides=[f"model.neighbor_order={args.neighbor_order}"]).eval()
    pp = theirs.dense_head.model_cfg.POST_PROCESSING
    ours.proposals = ProposalLayer(pre_nms_top_n_test=pp.MAX_OBJ_PER_SAMPLE,
                                   post_nms_top_n_test=pp.NMS_CONFIG.NMS_POST_MAXSIZE,
                                   nms_iou_test=pp.NMS_CONFIG.NMS_THRESH, score_threshold=pp.SCORE_THRESH).eval()
    points = np.fromfile(args.frame, np.float32).reshape(-1, 4)
    batch = voxelize_as_openpcdet(points, cfg)
    cloud = torch.from_numpy(points)

    raw: dict = {}

    def steer(hm):
        """The same elementwise map for both (exact in float: equal inputs, equal outputs)."""
        return hm * args.logit_scale + heatmap_offset(batch, tuple(hm.shape)) + args.logit_shift

    box_maps = (("center", "center"), ("center_z", "center_z"), ("dim", "dim"))   # theirs, ours

    def their_hook(mod, inp, out):
        raw["theirs"] = {k: v.clone() for k, v in out.items()}
        out["hm"] = steer(out["hm"])
        for t, _ in box_maps:
            out[t] = out[t] * args.box_scale
        return out

    def our_hook(mod, inp, out):
        raw["ours"] = out
        return out._replace(heatmap=steer(out.heatmap), **{o: getattr(out, o) * args.box_scale for _, o in box_maps})

    theirs.dense_head.heads_list[0].register_forward_hook(their_hook)
    ours.head.register_forward_hook(our_hook)
    calibrate_batchnorm(ours, cloud)     # with the hook: the RoIs where the points are, as below
    copy_into_openpcdet(ours, theirs)
    t0 = time.perf_counter()
    with torch.no_grad():
        final_theirs, _ = theirs(batch)
    t1 = time.perf_counter()
    with torch.no_grad():
        voxels = ours.voxelizer([cloud])
        bev, stages = ours.encoder.forward_multi_scale(voxels)
        first = ours.first_stage([cloud])
        rois = ours.propose(first)
        second = ours.second_stage([cloud], first, rois)
        refined = ours._detections(second)[0]
        final = ours.postprocess([refined])[0].detections
    t2 = time.perf_counter()

    rep: dict = {"frame": args.frame.split("shared/")[-1], "points": int(len(points)),
                 "neighbor_order": args.neighbor_order,
                 "heatmap_logits": {"scale": args.logit_scale, "shift": args.logit_shift},
                 "box_maps_scale": args.box_scale,
                 "seconds": {"openpcdet_on_cpu": round(t1 - t0, 1), "ours": round(t2 - t1, 1)}}
    ca, fa = by_coords(voxels.coords, voxels.features.sum(1) / voxels.num_points[:, None].clamp_min(1))
    cb, fb = by_coords(batch["voxel_coords"], batch["voxel_features"])
    rep["voxels"] = {"count": [int(len(ca)), int(len(cb))], "same_cells": bool(torch.equal(ca, cb)),
                     "mean_vfe": diff(fa, fb) if torch.equal(ca, cb) else None}
    for k in ("x_conv1", "x_conv2", "x_conv3", "x_conv4"):
        ia, xa = by_coords(stages[k].indices, stages[k].features)
        ib, xb = by_coords(batch["multi_scale_3d_features"][k].indices, batch["multi_scale_3d_features"][k].features)
        rep[k] = {"active": [int(len(ia)), int(len(ib))], "same_indices": bool(torch.equal(ia, ib)),
                  **(diff(xa, xb) if torch.equal(ia, ib) else {})}
    rep["bev_256"] = diff(bev, batch["spatial_features"])
    rep["rpn_512"] = diff(ours.backbone(bev), batch["spatial_features_2d"])
    for t, o in (("hm", "heatmap"), ("center", "center"), ("center_z", "center_z"), ("dim", "dim"), ("rot", "rot")):
        rep[f"center_head.{t}"] = diff(getattr(raw["ours"], o), raw["theirs"][t])
    r = rois.frames()[0]
    n = len(r.boxes)
    rep["rois"] = {"count": [n, int(batch["rois"].shape[1])], "boxes": diff(r.boxes, batch["rois"][0, :n]),
                   "scores": diff(r.scores, batch["roi_scores"][0, :n]),
                   "labels_equal": bool(torch.equal(r.labels + 1, batch["roi_labels"][0, :n].long())),
                   "tied_scores": int(len(r.scores) - len(torch.unique(r.scores)))}
    kp = second.keypoints
    rep["keypoints"] = {"count": [int(len(kp.xyz)), int(len(batch["point_coords"]))],
                        "xyz": diff(kp.xyz, batch["point_coords"][:, 1:4]),
                        "features_before_fusion": diff(kp.features_before_fusion, batch["point_features_before_fusion"]),
                        "features": diff(kp.features, batch["point_features"]),
                        "foreground_logits": diff(second.keypoint_logits.reshape(-1),
                                                  theirs.point_head.forward_ret_dict["point_cls_preds"].reshape(-1))}
    tb = batch["batch_box_preds"].reshape(-1, 7)
    rep["refined"] = {"count": [int(len(refined.boxes)), int(len(tb))], "boxes": diff(refined.boxes, tb),
                      "scores": diff(refined.scores, torch.sigmoid(batch["batch_cls_preds"].reshape(-1)))}
    fb_, fs_, fl_ = (final_theirs[0][k] for k in ("pred_boxes", "pred_scores", "pred_labels"))
    rep["final"] = {"count": [int(len(final.boxes)), int(len(fb_))], "boxes": diff(final.boxes, fb_),
                    "scores": diff(final.scores, fs_)}
    if len(final.boxes) == len(fb_):
        rep["final"]["labels_equal"] = bool(torch.equal(final.labels + 1, fl_.long()))
        rep["final"]["boxes_equal_scores_in_either_order"] = diff(canonical(final.boxes, final.scores)[0],
                                                                  canonical(fb_, fs_)[0])
    # Controls: what the same comparison reads when one layer's weights are 1 % larger
    with torch.no_grad():
        ours.encoder.conv_input[0].weight.mul_(1.01)
        rep["control_bev_first_conv_1pc_larger"] = diff(ours.encoder(ours.voxelizer([cloud])),
                                                        batch["spatial_features"])
        ours.encoder.conv_input[0].weight.div_(1.01)
        ours.roi_head.shared_fc_layer[0].weight.mul_(1.01)
        again = ours._detections(ours.second_stage([cloud], first, rois))[0]
        rep["control_refined_boxes_first_roi_fc_1pc_larger"] = diff(again.boxes, tb)
    return rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--openpcdet", default=os.environ.get("OPENPCDET", ""), help="OpenPCDet checkout (repository root)")
    ap.add_argument("--frame", default=str(HERE.parents[2] / "shared/kitti_samples/training/velodyne_reduced/000134.bin"))
    ap.add_argument("--neighbor-order", default="first", choices=["first", "nearest"])
    ap.add_argument("--logit-scale", type=float, default=0.25,
                    help="heatmap logits times this, before the offset (1: raw; 17.9 saturates float32's sigmoid)")
    ap.add_argument("--logit-shift", type=float, default=-5.0, help="added to the heatmap logits after the offset")
    ap.add_argument("--box-scale", type=float, default=0.05,
                    help="center, center_z and dim maps times this (random weights give offsets of 30 cells "
                         "and log-sizes of 34; 1: raw)")
    ap.add_argument("--out", default=str(HERE / "pv_rcnn_pp_000134.json"))
    args = ap.parse_args()
    if not args.openpcdet:
        ap.error("--openpcdet (or OPENPCDET) must name an OpenPCDet checkout")
    rep = compare(args)
    tmp = Path(args.out).with_suffix(".tmp")
    tmp.write_text(json.dumps(rep, indent=1) + "\n")
    os.replace(tmp, args.out)                       # written whole or not at all
    print(json.dumps(rep, indent=1))


if __name__ == "__main__":
    main()
