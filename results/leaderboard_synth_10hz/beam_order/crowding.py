"""How many of a car's points the CPU pillar grid keeps at test time, and which.

    python results/leaderboard_synth_10hz/beam_order/crowding.py OLD_ROOT NEW_ROOT [OUT.json]

Every 4th val frame of the default set; its points voxelized as ``pointpillars_cpu`` does at test
time (0.32 m pillars, at most 32 points a pillar, 12,000 pillars), the points kept compared with
all the points inside each car's box, by distance band: the share dropped and the median of
(mean z of the kept points - mean z of all). Three orders of the same points: the old root's
file order (bottom beam first), a random permutation of it (what training sees:
``shuffle_points``), and the new root's file order (top beam first, KITTI's).
"""
from __future__ import annotations

import json
import sys

import numpy as np
import torch

from bench.data.dataset import KittiDataset
from models.encoders.voxelize import Voxelizer
from models.two_stage.ops import points_in_boxes_first

RANGE = [0, -39.68, -3, 69.12, 39.68, 1]
BANDS = (("0-20", 0, 20), ("20-40", 20, 40), ("40-", 40, 1e9))


def car_stats(ds: KittiDataset, shuffle: bool) -> dict:
    vox = Voxelizer(RANGE, [0.32, 0.32, 4.0], 32, [8000, 12000]).eval()
    out = {b: {"dropped": [], "dz_mean": []} for b, _, _ in BANDS}
    for i in range(0, len(ds), 4):
        s = ds[i]
        p = s.points[torch.randperm(len(s.points), generator=torch.Generator().manual_seed(i))] if shuffle else s.points
        v = vox([p])
        kept = v.features[torch.arange(v.features.shape[1])[None] < v.num_points[:, None]]
        cars = s.boxes[s.labels == 0]
        if len(cars) == 0:
            continue
        in_all, in_kept = points_in_boxes_first(p[:, :3], cars), points_in_boxes_first(kept[:, :3], cars)
        for k, box in enumerate(cars):
            za, zk = p[in_all == k, 2], kept[in_kept == k, 2]
            if len(za) < 5:
                continue
            r = float(box[:2].norm())
            band = next(b for b, lo, hi in BANDS if lo <= r < hi)
            out[band]["dropped"].append(1 - len(zk) / len(za))
            out[band]["dz_mean"].append(float(zk.mean() - za.mean()) if len(zk) else float("nan"))
    return {b: {"cars": len(d["dropped"]), "dropped_share_mean": round(float(np.mean(d["dropped"])), 3),
                "dz_mean_median_m": round(float(np.nanmedian(d["dz_mean"])), 3),
                "dz_mean_p10_m": round(float(np.nanpercentile(d["dz_mean"], 10)), 3)} for b, d in out.items()}


def main() -> None:
    torch.set_num_threads(1)
    old, new = sys.argv[1], sys.argv[2]
    names = ["Car", "Pedestrian", "Cyclist"]
    rep = {"bottom_first_file_order": car_stats(KittiDataset(old, "val", names, RANGE, fov_only=True), False),
           "bottom_first_shuffled": car_stats(KittiDataset(old, "val", names, RANGE, fov_only=True), True),
           "top_first_file_order": car_stats(KittiDataset(new, "val", names, RANGE, fov_only=True), False)}
    text = json.dumps(rep, indent=1)
    if len(sys.argv) > 3:
        open(sys.argv[3], "w").write(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
