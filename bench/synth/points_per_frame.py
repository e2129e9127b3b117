"""Points per frame of each sensor preset against real KITTI frames (docs/data_fidelity.md).

    python -m bench.synth.points_per_frame --frames 40 --out results/data_fidelity/points_per_frame.json

simulates frames 0..N-1 of seed 0 (the frames ``generate`` writes first) for each preset and
counts, per frame, every return of the cast sector and the returns inside the camera image (the
points a KITTI detector trains on: ``FOV_POINTS_ONLY``, ``velodyne_reduced``). The real KITTI
frames under ``--kitti`` (default ``../shared/kitti_samples``, both splits) are counted the same
way, with their own calibration and image size. Writes the JSON and a Markdown table beside it.
"""
from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.data import kitti
from bench.io_atomic import atomic_write_json, atomic_write_text
from bench.synth.camera import IMAGE_SIZE, kitti_calib
from bench.synth.generate import frame_rng
from bench.synth.raycast import cast
from bench.synth.sampling import SceneConfig, sample_scene
from bench.synth.sensors import get_sensor

PRESETS = ("hdl64", "hdl64_10hz", "ugv32")


def simulated_counts(preset: str, frames: int, seed: int = 0) -> dict[str, list[int]]:
    """Per frame: ``all`` returns of the cast sector and ``fov`` returns inside the image."""
    sensor, calib = get_sensor(preset), kitti_calib()
    out: dict[str, list[int]] = {"all": [], "fov": []}
    for i in range(frames):
        rng = frame_rng(seed, i)
        scan = cast(sample_scene(rng, SceneConfig(), mount_height=sensor.mount_height), sensor, rng)
        pts = torch.from_numpy(scan.points)
        out["all"].append(len(pts))
        out["fov"].append(int(kitti.fov_mask(pts, calib, IMAGE_SIZE).sum()))
    return out


def kitti_counts(root: Path) -> list[dict[str, Any]]:
    """Per real frame of every split listed under ``root/ImageSets``: its stored and in-image points."""
    rows = []
    for split_file in sorted((root / "ImageSets").glob("*.txt")):
        split = split_file.stem
        velodyne = "velodyne" if (root / kitti.split_folder(split) / "velodyne").is_dir() else "velodyne_reduced"
        for frame_id in kitti.read_split(root, split):
            paths = kitti.frame_paths(root, split, frame_id, velodyne)
            pts = torch.from_numpy(kitti.read_points(paths["points"]))
            fov = kitti.fov_mask(pts, kitti.read_calib(paths["calib"]), kitti.read_image_size(paths["image"]))
            rows.append({"split": split, "frame": frame_id, "folder": velodyne, "stored": len(pts),
                         "fov": int(fov.sum())})
    return rows


def _summary(values: list[int]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p10": float(np.percentile(v, 10)),
            "p90": float(np.percentile(v, 90))}


def measure(frames: int, kitti_root: Path | None) -> dict[str, Any]:
    """The figures written by :func:`main` (see the module docstring)."""
    result: dict[str, Any] = {"command": "python -m " + " ".join(["bench.synth.points_per_frame", *sys.argv[1:]]),
                              "frames": frames, "seed": 0, "host": platform.node(), "presets": {}}
    for preset in PRESETS:
        s = get_sensor(preset)
        counts = simulated_counts(preset, frames)
        result["presets"][preset] = {"azimuth_step_deg": s.azimuth_step_deg, "rays": s.n_rays,
                                     "all": _summary(counts["all"]), "fov": _summary(counts["fov"])}
    result["kitti"] = kitti_counts(kitti_root) if kitti_root is not None and kitti_root.is_dir() else []
    return result


def markdown(result: dict[str, Any]) -> str:
    lines = [f"# Points per frame (`{result['command']}`)", "",
             (f"Simulated: frames 0..{result['frames'] - 1} of seed 0, each preset. 'in image' = returns that "
              f"project into the 1242 x 375 camera image (what a KITTI detector trains on)."), "",
             "| source | azimuth step | rays | all returns (mean) | in image: mean | median | p10 | p90 |",
             "|---|---|---|---|---|---|---|---|"]
    for name, p in result["presets"].items():
        f = p["fov"]
        lines.append(f"| {name} | {p['azimuth_step_deg']} deg | {p['rays']:,} | {p['all']['mean']:,.0f} | "
                     f"{f['mean']:,.0f} | {f['median']:,.0f} | {f['p10']:,.0f} | {f['p90']:,.0f} |")
    for r in result["kitti"]:
        lines.append(f"| KITTI {r['split']} {r['frame']} ({r['folder']}) | (HDL-64E, 10 Hz) | | {r['stored']:,} stored | "
                     f"{r['fov']:,} | | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--kitti", type=Path, default=Path(__file__).resolve().parents[2].parent / "shared" / "kitti_samples")
    ap.add_argument("--out", type=Path, required=True, help="JSON path; the Markdown table goes beside it (.md)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    result = measure(args.frames, args.kitti)
    atomic_write_json(args.out, result)
    atomic_write_text(args.out.with_suffix(".md"), markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
