"""Seeded KITTI-like label sets (ground truth + noisy predictions) for benchmarks and cross-checks.

Ground truth per frame: Cars, Vans, Pedestrians, Person_sitting, Cyclists, Trucks, Misc and
DontCare regions, with random truncation / occlusion, camera-frame 3D boxes and the 2D boxes of
their projection through a KITTI-like pinhole (f = 721.5 px, principal point (609.6, 172.9)).
Predictions: jittered copies of most objects (some with the wrong class, some missed),
duplicates and false positives, with scores that loosely follow the jitter. Nothing here
claims to look like a detector; it exercises every branch of the devkit's logic.
"""
from __future__ import annotations

import numpy as np

from bench.data.types import KittiObjects

FOCAL, CU, CV = 721.5377, 609.5593, 172.854
IMAGE_W, IMAGE_H = 1242.0, 375.0
_CLASSES = ("Car", "Van", "Pedestrian", "Person_sitting", "Cyclist", "Truck", "Misc")
_CLASS_P = (0.45, 0.07, 0.2, 0.03, 0.15, 0.05, 0.05)
_DIMS = {"Car": (1.5, 1.6, 3.9), "Van": (2.2, 1.9, 5.0), "Pedestrian": (1.75, 0.65, 0.85),
         "Person_sitting": (1.25, 0.6, 0.8), "Cyclist": (1.75, 0.6, 1.75), "Truck": (3.3, 2.6, 10.0),
         "Misc": (1.8, 1.5, 3.5)}


def _image_boxes(dims: np.ndarray, loc: np.ndarray, ry: np.ndarray) -> np.ndarray:
    """2D boxes (K, 4) of camera boxes projected by the pinhole, clipped to the image."""
    h, w, l = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    xs = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * 0.5 * l
    zs = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * 0.5 * w
    ys = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    X = c * xs + s * zs + loc[:, 0:1]
    Z = -s * xs + c * zs + loc[:, 2:3]
    Y = ys + loc[:, 1:2]
    Z = np.maximum(Z, 0.5)
    u, v = FOCAL * X / Z + CU, FOCAL * Y / Z + CV
    box = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], 1)
    box[:, [0, 2]] = box[:, [0, 2]].clip(0, IMAGE_W - 1)
    box[:, [1, 3]] = box[:, [1, 3]].clip(0, IMAGE_H - 1)
    return box


def _objects(names, trunc, occ, dims, loc, ry, score=None) -> KittiObjects:
    bbox = _image_boxes(dims, loc, ry)
    alpha = ry - np.arctan2(loc[:, 0], loc[:, 2])
    alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
    return KittiObjects(name=np.asarray(names, dtype="<U16"), truncated=trunc, occluded=occ.astype(np.int64),
                        alpha=alpha, bbox=bbox, dimensions=dims, location=loc, rotation_y=ry, score=score)


def _ground_truth(rng: np.random.Generator, n: int, n_dc: int) -> KittiObjects:
    names = rng.choice(_CLASSES, size=n, p=_CLASS_P)
    base = np.array([_DIMS[c] for c in names]).reshape(-1, 3)
    dims = base * rng.uniform(0.85, 1.15, size=(n, 3))
    z = rng.uniform(4.0, 60.0, n)
    x = rng.uniform(-0.6, 0.6, n) * z
    y = 1.65 + rng.normal(0, 0.1, n)
    loc = np.stack([x, y, z], 1)
    ry = rng.uniform(-np.pi, np.pi, n)
    trunc = np.where(rng.random(n) < 0.7, 0.0, rng.uniform(0, 0.9, n)).round(2)
    occ = rng.choice(4, size=n, p=(0.5, 0.25, 0.2, 0.05))
    objs = _objects(names, trunc, occ, dims, loc, ry)
    if n_dc:
        left = rng.uniform(0, IMAGE_W - 60, n_dc)
        top = rng.uniform(120, 200, n_dc)
        dc_box = np.stack([left, top, left + rng.uniform(10, 60, n_dc), top + rng.uniform(8, 40, n_dc)], 1)
        objs = KittiObjects(
            name=np.concatenate([objs.name, np.full(n_dc, "DontCare", dtype="<U16")]),
            truncated=np.concatenate([objs.truncated, np.full(n_dc, -1.0)]),
            occluded=np.concatenate([objs.occluded, np.full(n_dc, -1)]),
            alpha=np.concatenate([objs.alpha, np.full(n_dc, -10.0)]),
            bbox=np.concatenate([objs.bbox, dc_box]),
            dimensions=np.concatenate([objs.dimensions, np.full((n_dc, 3), -1.0)]),
            location=np.concatenate([objs.location, np.full((n_dc, 3), -1000.0)]),
            rotation_y=np.concatenate([objs.rotation_y, np.full(n_dc, -10.0)]))
    return objs


def _predictions(rng: np.random.Generator, gt: KittiObjects, n_fp: int, noise: float,
                 score_decimals: int) -> KittiObjects:
    care = np.flatnonzero(gt.name != "DontCare")
    keep = care[rng.random(len(care)) < 0.85]
    dup = keep[rng.random(len(keep)) < 0.15]
    src = np.concatenate([keep, dup])
    k = len(src)
    names = gt.name[src].copy()
    eval_names = np.array(["Car", "Pedestrian", "Cyclist"])
    names = np.where(np.isin(names, eval_names) | (rng.random(k) < 0.3), names, rng.choice(eval_names, size=k))
    confuse = rng.random(k) < 0.08
    names[confuse] = rng.choice(eval_names, size=int(confuse.sum()))
    err = rng.normal(0, noise, size=(k, 3))
    loc = gt.location[src] + err * np.array([1.0, 0.3, 1.5]) * (1 + gt.location[src][:, 2:3] / 40)
    dims = gt.dimensions[src] * np.exp(rng.normal(0, noise * 0.5, size=(k, 3)))
    ry = gt.rotation_y[src] + rng.normal(0, noise, k) + np.where(rng.random(k) < 0.1, np.pi, 0)
    quality = np.exp(-np.linalg.norm(err, axis=1))
    score = np.clip(0.6 * quality + 0.4 * rng.random(k), 0.001, 0.999)
    # false positives anywhere in the field of view
    z = rng.uniform(4.0, 60.0, n_fp)
    fp_names = rng.choice(eval_names, size=n_fp, p=(0.6, 0.25, 0.15))
    fp_dims = np.array([_DIMS[c] for c in fp_names]).reshape(-1, 3) * rng.uniform(0.85, 1.15, size=(n_fp, 3))
    fp_loc = np.stack([rng.uniform(-0.6, 0.6, n_fp) * z, 1.65 + rng.normal(0, 0.1, n_fp), z], 1)
    fp_ry = rng.uniform(-np.pi, np.pi, n_fp)
    fp_score = rng.uniform(0.001, 0.7, n_fp)
    names = np.concatenate([names, fp_names])
    dims = np.concatenate([dims, fp_dims])
    loc = np.concatenate([loc, fp_loc])
    ry = np.concatenate([ry, fp_ry])
    score = np.concatenate([score, fp_score]).round(score_decimals)
    order = rng.permutation(len(names))
    n = len(names)
    return _objects(names[order], np.zeros(n), np.zeros(n), dims[order], loc[order],
                    (ry[order] + np.pi) % (2 * np.pi) - np.pi, score[order])


def _dontcare_around(rng: np.random.Generator, gt: KittiObjects, pred: KittiObjects, n: int) -> KittiObjects:
    """Add ``n`` DontCare regions, each a slightly enlarged 2D box of a random prediction
    (so the devkit's DontCare rule has something to do)."""
    if n == 0 or len(pred) == 0:
        return gt
    pick = rng.integers(0, len(pred), n)
    grow = rng.uniform(0.9, 1.3, size=(n, 1))
    c = (pred.bbox[pick, :2] + pred.bbox[pick, 2:]) / 2
    half = (pred.bbox[pick, 2:] - pred.bbox[pick, :2]) / 2 * grow
    box = np.concatenate([c - half, c + half], 1)
    return KittiObjects(
        name=np.concatenate([gt.name, np.full(n, "DontCare", dtype="<U16")]),
        truncated=np.concatenate([gt.truncated, np.full(n, -1.0)]),
        occluded=np.concatenate([gt.occluded, np.full(n, -1)]),
        alpha=np.concatenate([gt.alpha, np.full(n, -10.0)]), bbox=np.concatenate([gt.bbox, box]),
        dimensions=np.concatenate([gt.dimensions, np.full((n, 3), -1.0)]),
        location=np.concatenate([gt.location, np.full((n, 3), -1000.0)]),
        rotation_y=np.concatenate([gt.rotation_y, np.full(n, -10.0)]))


def make_label_set(num_frames: int, gt_per_frame: float = 10.0, det_per_frame: float = 20.0,
                   seed: int = 0, noise: float = 0.25, score_decimals: int = 4,
                   dontcare_on_predictions: float = 0.0) -> tuple[list[KittiObjects], list[KittiObjects]]:
    """``num_frames`` frames of ground truth (about ``gt_per_frame`` objects plus ~2 DontCare) and
    predictions (about ``det_per_frame``: ~0.98 per object from jittered copies, the rest false
    positives). ``score_decimals`` rounds scores (few decimals: many ties);
    ``dontcare_on_predictions`` adds that many DontCare regions per frame (Poisson mean) around
    predictions. Deterministic for a seed (numpy's PCG64)."""
    rng = np.random.default_rng(seed)
    gts, preds = [], []
    for _ in range(num_frames):
        n = int(rng.poisson(gt_per_frame))
        gt = _ground_truth(rng, n, int(rng.poisson(2)))
        n_fp = max(0, int(rng.poisson(max(det_per_frame - 0.98 * n, 0.0))))
        gts.append(gt)
        pred = _predictions(rng, gt, n_fp, noise, score_decimals)
        if dontcare_on_predictions > 0:
            gt = _dontcare_around(rng, gt, pred, int(rng.poisson(dontcare_on_predictions)))
        gts[-1] = gt
        preds.append(pred)
    return gts, preds
