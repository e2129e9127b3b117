"""How far GT-sampled boxes float above or sink below the target frame's road, with and without
road planes (docs/data_fidelity.md).

    python -m bench.data.paste_heights --root data/synth_hdl64_10hz_n200_s0 --generate 200 \\
        --out results/data_fidelity/paste_heights.json

For every frame of the train split as a target, the dataset's GT sampler (configs/dataset/synth.yaml's
counts: 15 / 15 / 15 drawn a frame) pastes objects twice from the same random draw: at the heights
recorded in their source frames, and set on the target's road plane. Per pasted box it records the
BEV distance and the gap between the box's bottom and the target's road (its planes file) under
the box's centre, and per frame the real and the pasted cars. ``--generate N`` first simulates N
frames (hdl64_10hz, seed 0) into ``--root`` when it holds no dataset.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.data import kitti
from bench.data.dataset import KittiDataset
from bench.data.default import _generate_atomically
from bench.data.gt_database import GTSampler
from bench.data.road_plane import plane_height_lidar
from bench.data.types import CLASS_NAMES
from bench.io_atomic import atomic_write_json, atomic_write_text

COUNTS = {"Car": 15, "Pedestrian": 15, "Cyclist": 15}
RANGE = (0, -39.68, -3, 69.12, 39.68, 1)
BINS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 80.0)


def frame_gaps(ds: KittiDataset, sampler: GTSampler, i: int, seed: int) -> dict[str, Any]:
    """Frame i as the target: the bottom-to-road gap (K,) of each pasted box without and with its
    road plane, the boxes' distances (K,) and classes, and the frame's real car count."""
    objs, calib = ds.ground_truth(i), ds.calib(i)
    boxes, labels = kitti.kitti_to_lidar(objs, calib, CLASS_NAMES)
    diff = torch.from_numpy(kitti.difficulty_levels(objs)[np.isin(objs.name, CLASS_NAMES)])
    obstacles = kitti.lidar_boxes(kitti.select(objs, objs.name != "DontCare"), calib)
    plane = ds.road_plane(i)
    points = ds.points(i)
    out = {}
    for key, p in (("recorded", None), ("on_plane", plane)):
        pasted = sampler(points, boxes, labels, diff, obstacles, np.random.default_rng([seed, i]), calib, None, p)
        new, new_labels = pasted.boxes[len(boxes):], pasted.labels[len(boxes):]
        ground = plane_height_lidar(new[:, :3], plane, calib)
        out[key] = (new[:, 2] - new[:, 5] / 2 - ground).numpy()
    out["distance"] = torch.hypot(new[:, 0], new[:, 1]).numpy()
    out["label"] = new_labels.numpy()
    out["real_cars"] = int((labels == 0).sum())
    return out


def _stats(gap: np.ndarray) -> dict[str, float]:
    if len(gap) == 0:
        return {"n": 0}
    return {"n": len(gap), "sd": float(gap.std()), "median_abs": float(np.median(np.abs(gap))),
            "p10": float(np.percentile(gap, 10)), "p90": float(np.percentile(gap, 90))}


def measure(root: Path, split: str = "train", seed: int = 0) -> dict[str, Any]:
    """The figures :func:`main` writes (see the module docstring)."""
    ds = KittiDataset(root, split, CLASS_NAMES, RANGE)
    sampler = GTSampler(root, CLASS_NAMES, COUNTS, min_points={c: 5 for c in CLASS_NAMES},
                        limit_whole_scene=False, use_road_plane=True)
    frames = [frame_gaps(ds, sampler, i, seed) for i in range(len(ds))]
    cat = {k: np.concatenate([f[k] for f in frames]) for k in ("recorded", "on_plane", "distance", "label")}
    cars = cat["label"] == 0
    by_distance = []
    for lo, hi in itertools.pairwise(BINS):
        m = cars & (cat["distance"] >= lo) & (cat["distance"] < hi)
        by_distance.append({"range_m": [lo, hi], "recorded": _stats(cat["recorded"][m]),
                            "on_plane": _stats(cat["on_plane"][m])})
    pasted_cars = [int((f["label"] == 0).sum()) for f in frames]
    return {
        "command": "python -m " + " ".join(["bench.data.paste_heights", *sys.argv[1:]]),
        "root": str(root), "split": split, "frames": len(ds), "sample_counts": COUNTS,
        "cars": {"recorded": _stats(cat["recorded"][cars]), "on_plane": _stats(cat["on_plane"][cars])},
        "cars_by_distance": by_distance,
        "all_classes": {"recorded": _stats(cat["recorded"]), "on_plane": _stats(cat["on_plane"])},
        "per_frame": {"real_cars_mean": float(np.mean([f["real_cars"] for f in frames])),
                      "pasted_cars_mean": float(np.mean(pasted_cars)), "pasted_cars_max": int(max(pasted_cars))},
    }


def markdown(r: dict[str, Any]) -> str:
    def row(name: str, s: dict[str, float]) -> str:
        if not s.get("n"):
            return f"| {name} | 0 | | | |"
        return f"| {name} | {s['n']} | {s['sd']:.3f} | {s['median_abs']:.3f} | {s['p10']:+.3f} / {s['p90']:+.3f} |"

    lines = [f"# Pasted boxes' bottom against the target road (`{r['command']}`)", "",
             (f"{r['frames']} target frames ({r['split']} split of `{r['root']}`). Gap = box bottom - road "
              f"under its centre, metres (+ floats, - sinks)."), "",
             "| cars | boxes | sd | median abs | p10 / p90 |", "|---|---|---|---|---|",
             row("recorded heights (before)", r["cars"]["recorded"]), row("on the target plane", r["cars"]["on_plane"])]
    lines += ["", "| cars, BEV distance | boxes | sd (recorded) | median abs (recorded) | p10 / p90 (recorded) |",
              "|---|---|---|---|---|"]
    lines += [row(f"{b['range_m'][0]:.0f}-{b['range_m'][1]:.0f} m", b["recorded"]) for b in r["cars_by_distance"]]
    pf = r["per_frame"]
    lines += ["", (f"Per frame: {pf['real_cars_mean']:.1f} real cars, {pf['pasted_cars_mean']:.1f} pasted "
                   f"(max {pf['pasted_cars_max']}).")]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--generate", type=int, default=0, help="simulate this many frames into --root if it is absent")
    ap.add_argument("--out", type=Path, required=True, help="JSON path; the Markdown goes beside it (.md)")
    args = ap.parse_args(argv)
    if args.generate and not args.root.exists():
        _generate_atomically(args.root, {"num_frames": args.generate, "sensor": "hdl64_10hz", "seed": 0,
                                         "progress": False})
    result = measure(args.root)
    atomic_write_json(args.out, result)
    atomic_write_text(args.out.with_suffix(".md"), markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
