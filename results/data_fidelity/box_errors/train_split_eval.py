"""Score a trained checkpoint on the first N frames of its own train split (no augmentation, no
GT sampling, the val split's evaluation otherwise): an AP as high there as on val says the model
underfits rather than overfits.

    python results/data_fidelity/box_errors/train_split_eval.py RUN/checkpoints/epoch_020.pt OUT_DIR [N]

writes OUT_DIR/predictions/ and OUT_DIR/split.txt (the frames, for bench.eval.box_errors --split)
and OUT_DIR/ap.json.
"""
from __future__ import annotations

import sys
from pathlib import Path

from bench import api
from bench.data.default import resolve_root
from bench.data.kitti import read_split
from bench.io_atomic import atomic_write_json
from bench.loop import engine


def main(argv: list[str]) -> None:
    checkpoint, out = argv[0], Path(argv[1])
    frames = int(argv[2]) if len(argv) > 2 else 200
    loaded = api.load(checkpoint)
    cfg = loaded.cfg
    cfg.eval.max_frames, cfg.train.progress = frames, False
    cfg.eval.speed.iterations, cfg.eval.speed.warmup = 1, 1      # the timing is not the point here
    ds = engine.build_dataset(cfg.dataset, cfg.dataset.train_split, cfg.model.point_cloud_range, train=False)
    report = api.evaluate(loaded.model, ds, cfg, out)
    ids = read_split(resolve_root(cfg.dataset.root), str(cfg.dataset.train_split))[:report.val_frames]
    (out / "split.txt").write_text("".join(f"{i}\n" for i in ids))
    atomic_write_json(out / "ap.json", {"checkpoint": loaded.checkpoint, "split": str(cfg.dataset.train_split),
                                        "frames": report.val_frames, "ap": report.ap})
    car = report.ap["Car"]
    print(f"{report.val_frames} train frames: Car 3D AP_R40 moderate {car['3d']['R40']['moderate']:.2f}, "
          f"BEV {car['bev']['R40']['moderate']:.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
