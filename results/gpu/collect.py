"""Gather every ``profile.json`` and ``train_speed.json`` under a results folder into one JSON file (the device tool
brings back at most 8 files, two folders deep), with a one-line summary per record on stdout.

usage: python results/gpu/collect.py RESULTS_DIR OUT_JSON
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from bench.io_atomic import atomic_write_json


def _summary(rec: dict) -> str:
    if "variants" in rec:   # bench.profile mode=train
        steps = {k: v.get("step_s_median") for k, v in rec["variants"].items()}
        mem = rec.get("memory", {}).get("train_all_variants", {})
        return (f"{rec.get('model')} train step (s, median) {steps} on {rec.get('device_name', rec.get('device'))}, "
                f"cuda peak {mem.get('cuda_allocated_peak_mb')} MB")
    speed = rec.get("speed", {})
    lat = speed.get("latency_ms", {}).get("median")
    mem = rec.get("memory", {}).get("inference", {})
    return (f"{rec.get('model')} {rec.get('precision')} {speed.get('device_name')}: "
            f"latency {lat} ms, fps {speed.get('fps')}, cuda peak {mem.get('cuda_allocated_peak_mb')} MB")


def main(results_dir: str, out: str) -> None:
    records = []
    paths = sorted([*Path(results_dir).rglob("profile.json"), *Path(results_dir).rglob("train_speed.json")])
    for path in paths:
        rec = json.loads(path.read_text())
        rec["source_path"] = str(path.relative_to(results_dir))
        records.append(rec)
        print(_summary(rec))
    atomic_write_json(Path(out), {"records": records})
    print(f"{len(records)} records -> {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
