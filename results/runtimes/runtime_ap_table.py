"""The tables of runtime_ap.md from the eval.json files of run_ap.sh.

    python results/runtimes/runtime_ap_table.py results/runtimes/runtime_ap

Per model: runtime x precision -> Car / Pedestrian / Cyclist 3D and BEV AP_R40 moderate with its
bootstrap 95 % interval, the difference to torch fp32 of the same checkpoint and frames, and the
evaluation's median latency; then the refused pairs with the reason bench.eval gave.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

CLASSES = ("Car", "Pedestrian", "Cyclist")
METRICS = ("3d", "bev")
ORDER = ("torch_fp32", "onnxruntime_fp32", "onnxruntime_int8", "openvino_fp32", "openvino_bf16")


def cell(rec: dict, ref: dict, cls: str, metric: str) -> str:
    """'AP [lo, hi] (+diff)' of one class / metric, moderate, R40."""
    ap = rec["ap"][cls][metric]["R40"]["moderate"]
    lo, hi = rec["ap"]["intervals"][cls][metric]["R40"]["moderate"]
    diff = ap - ref["ap"][cls][metric]["R40"]["moderate"]
    return f"{ap:.2f} [{lo:.1f}, {hi:.1f}] ({diff:+.2f})"


def tables(folder: Path) -> str:
    """Markdown of every model found in ``folder``."""
    out = []
    models = sorted({p.name.rsplit("_", 2)[0] for p in folder.glob("*_*_*.json")})
    for model in models:
        recs = {k: json.loads((folder / f"{model}_{k}.json").read_text()) for k in ORDER
                if (folder / f"{model}_{k}.json").is_file()}
        if "torch_fp32" not in recs:
            raise FileNotFoundError(f"{folder}/{model}_torch_fp32.json: the reference evaluation is missing")
        ref = recs["torch_fp32"]
        head = " | ".join(f"{c} {m.upper()}" for c in CLASSES for m in METRICS)
        out += [f"### {model} ({ref['val_frames']} val frames, {Path(ref['checkpoint']).name})", "",
                f"| runtime | precision | {head} | latency ms (median) |",
                "|---|---|" + "---|" * (len(CLASSES) * len(METRICS)) + "---|"]
        for rec in recs.values():
            cells = " | ".join(cell(rec, ref, c, m) for c in CLASSES for m in METRICS)
            out.append(f"| {rec.get('runtime', 'torch')} | {rec['precision']} | {cells} | "
                       f"{rec['speed']['latency_ms']['median']:.1f} |")
        for p in sorted(folder.glob(f"{model}_*.refused.txt")):
            out.append(f"\nRefused: `{p.name.removesuffix('.refused.txt')}`: {p.read_text().strip()}")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print(tables(Path(sys.argv[1])))
