"""Evaluate a trained run's checkpoint with the val clouds' point order changed (file order, a
fixed random permutation, reversed), or with another per-pillar point cap, to see what the
test-time first-N-of-a-crowded-voxel rule costs."""
import json
import sys

import torch

from bench import api

torch.set_num_threads(1)
ckpt, variant, out = sys.argv[1], sys.argv[2], sys.argv[3]
loaded = api.load(ckpt)
ds = loaded.val_dataset()
base = type(ds)
def getitem(self, i):
    s = base.__getitem__(self, i)
    n = len(s.points)
    if variant == "shuffled":
        s.points = s.points[torch.randperm(n, generator=torch.Generator().manual_seed(i))].contiguous()
    elif variant == "reversed":
        s.points = s.points.flip(0).contiguous()
    return s
ds.__class__ = type("Reordered", (base,), {"__getitem__": getitem})
if variant.startswith("cap"):
    loaded.model.voxelizer.max_points_per_voxel = int(variant[3:])
cfg = loaded.cfg
cfg.train.progress = False
rep = api.evaluate(loaded.model, ds, cfg, out)
car = {k: v for k, v in rep.ap.items()}
json.dump({"variant": variant, "ap": rep.ap}, open(out + "/ap.json", "w"), indent=1, default=str)
print(variant, json.dumps(rep.ap)[:3000])
