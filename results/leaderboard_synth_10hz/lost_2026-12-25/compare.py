"""Compare the learning curves of the 40-epoch runs lost with their machine on 2026-12-25 (this
folder) with the same runs started afresh at 09:04 (../runs/): every column but the timings.

    python results/leaderboard_synth_10hz/lost_2026-12-25/compare.py    # repo root
"""
from __future__ import annotations

import csv
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = HERE.parent / "runs"
TAG = "__eval.every=2,train.max_epochs=40,train.progress=false,train.until_plateau=true,train=cpu"
TIMES = {"train_wall_s", "train_cpu_s", "eval_wall_s", "wall_s", "eval_s"}


def main() -> None:
    for lost in sorted(HERE.glob("*/curve.csv")):
        again = RUNS / (lost.parent.name + TAG) / "curve.csv"
        if not again.exists():
            print(f"{lost.parent.name}: lost at epoch {list(csv.DictReader(lost.open()))[-1]['epoch']}, not run again")
            continue
        a, b = list(csv.DictReader(lost.open())), list(csv.DictReader(again.open()))
        diff = [(r["epoch"], k) for r, q in zip(a, b) for k in r if k not in TIMES and r[k] != q[k]]
        print(f"{lost.parent.name}: {len(a)} evaluations (to epoch {a[-1]['epoch']}) against the rerun's; "
              f"cells that differ outside the timings: {len(diff)} {diff[:5]}")


if __name__ == "__main__":
    main()
