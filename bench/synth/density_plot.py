"""Points per labelled car against distance, for both sensor presets (the README's figure).

    python -m bench.synth.density_plot --frames 300 --out results/synth_points_per_car.png

simulates ``--frames`` frames per preset (and hdl64 at KITTI's real 0.17 deg step) (seeds as ``generate``), counts the LiDAR points
inside each labelled Car box (not DontCare) exactly as one would count them in a real scan
(:func:`bench.geometry.boxes.points_in_boxes`), and writes a CSV (one row per car) beside the
PNG. When the real KITTI sample frames are present (``--kitti``, default
``../shared/kitti_samples``) their labelled cars are overlaid as a reference.
"""
from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import torch

from bench.data.kitti import kitti_to_lidar, read_calib, read_label, read_points
from bench.geometry.boxes import points_in_boxes
from bench.io_atomic import atomic_path, atomic_write_text
from bench.synth.camera import kitti_calib
from bench.synth.generate import frame_rng
from bench.synth.labels import label_objects_indexed
from bench.synth.raycast import cast
from bench.synth.sampling import SceneConfig, sample_scene
from bench.synth.sensors import get_sensor

FIELDS = ("source", "frame", "distance_m", "points", "occluded", "truncated")


SOURCES: dict[str, dict] = {
    "hdl64": {},
    # KITTI recorded its HDL-64E at 10 Hz, where one turn has ~2080 firings (0.17 deg), not the
    # 0.08 deg of the preset (the datasheet's 5 Hz figure); this variant shows the difference.
    "hdl64_10hz": {"azimuth_step_deg": 0.1728},
    "ugv32": {},
}


def car_density(source: str, frames: int, seed: int = 0) -> list[dict]:
    """One row per labelled Car of ``frames`` simulated frames: distance (m, BEV) and points in its box.

    ``source`` is a key of :data:`SOURCES` (a preset, possibly with fields overridden)."""
    sensor = get_sensor(source.split("_")[0], **SOURCES[source])
    calib = kitti_calib()
    rows = []
    for i in range(frames):
        rng = frame_rng(seed, i)
        scene = sample_scene(rng, SceneConfig(), mount_height=sensor.mount_height)
        scan = cast(scene, sensor, rng)
        objs, idx = label_objects_indexed(scene, scan, calib)
        cars = np.flatnonzero(objs.name == "Car")
        if len(cars) == 0:
            continue
        boxes = torch.from_numpy(scene.boxes()[idx[cars]])
        counts = points_in_boxes(torch.from_numpy(scan.points), boxes.float()).sum(0).numpy()
        for k, c, b in zip(cars, counts, boxes.numpy()):
            rows.append({"source": source, "frame": i, "distance_m": float(np.hypot(b[0], b[1])),
                         "points": int(c), "occluded": int(objs.occluded[k]), "truncated": float(objs.truncated[k])})
    return rows


def kitti_density(root: Path) -> list[dict]:
    """The same rows for the labelled cars of a real KITTI root's ``val`` frames (velodyne_reduced)."""
    rows = []
    split = root / "ImageSets" / "val.txt"
    if not split.is_file():
        return rows
    for fid in split.read_text().split():
        tr = root / "training"
        vel = tr / "velodyne_reduced" / f"{fid}.bin"
        if not vel.is_file():
            vel = tr / "velodyne" / f"{fid}.bin"
        pts = torch.from_numpy(read_points(vel))
        objs = read_label(tr / "label_2" / f"{fid}.txt")
        boxes, labels = kitti_to_lidar(objs, read_calib(tr / "calib" / f"{fid}.txt"), ["Car"])
        counts = points_in_boxes(pts, boxes.float()).sum(0).numpy() if len(boxes) else []
        cars = np.flatnonzero(objs.name == "Car")
        for k, c, b in zip(cars, counts, boxes.numpy()):
            rows.append({"source": "kitti", "frame": int(fid), "distance_m": float(np.hypot(b[0], b[1])),
                         "points": int(c), "occluded": int(objs.occluded[k]), "truncated": float(objs.truncated[k])})
    return rows


def plot(rows: list[dict], out: Path, title: str) -> None:
    """Scatter + binned median (log y) per source, written atomically to ``out``."""
    matplotlib.use("Agg")

    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    colours = {"hdl64": "tab:blue", "hdl64_10hz": "tab:green", "ugv32": "tab:orange"}
    labels = {"hdl64": "hdl64 (0.08 deg)", "hdl64_10hz": "hdl64 at 0.17 deg (KITTI's 10 Hz)", "ugv32": "ugv32"}
    bins = np.arange(0, 85, 5.0)
    for src, colour in colours.items():
        r = [x for x in rows if x["source"] == src]
        if not r:
            continue
        d = np.array([x["distance_m"] for x in r])
        p = np.array([x["points"] for x in r])
        ax.scatter(d, np.maximum(p, 0.8), s=3, alpha=0.15, color=colour, linewidths=0)
        centres, med = [], []
        for lo in bins[:-1]:
            m = (d >= lo) & (d < lo + 5)
            if m.sum() >= 5:
                centres.append(lo + 2.5)
                med.append(np.median(p[m]))
        ax.plot(centres, np.maximum(med, 0.8), "-o", ms=3, color=colour, label=f"{labels[src]}: median ({len(r)} cars)")
    real = [x for x in rows if x["source"] == "kitti"]
    if real:
        ax.scatter([x["distance_m"] for x in real], [max(x["points"], 0.8) for x in real], marker="x", s=40,
                   color="black", label=f"real KITTI sample cars ({len(real)})")
    ax.set_yscale("log")
    ax.set_xlabel("distance to car centre (m, bird's-eye view)")
    ax.set_ylabel("LiDAR points inside the label box")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def write_csv(rows: list[dict], path: Path) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.3f}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, buf.getvalue())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300, help="frames simulated per preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/synth_points_per_car.png"))
    ap.add_argument("--csv", type=Path, default=None, help="default: --out with .csv")
    ap.add_argument("--kitti", type=Path, default=Path("../shared/kitti_samples"),
                    help="a real KITTI root to overlay (skipped when absent)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = [row for src in SOURCES for row in car_density(src, args.frames, args.seed)]
    if args.kitti.is_dir():
        rows += kitti_density(args.kitti)
    else:
        print(f"density_plot: no real KITTI overlay, {args.kitti} is absent")
    write_csv(rows, args.csv or args.out.with_suffix(".csv"))
    plot(rows, args.out, f"Points per labelled car vs distance ({args.frames} simulated frames per sensor)")
    for src in (*SOURCES, "kitti"):
        r = [x for x in rows if x["source"] == src]
        for lo, hi in ((0, 10), (10, 20), (20, 30), (30, 50), (50, 80)):
            p = [x["points"] for x in r if lo <= x["distance_m"] < hi]
            if p:
                print(f"{src:10s} {lo:2d}-{hi:2d} m: {len(p):4d} cars, median {np.median(p):7.1f} points")
    print(f"wrote {args.out} and {args.csv or args.out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
