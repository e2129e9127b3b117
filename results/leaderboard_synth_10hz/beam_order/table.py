"""Car AP_R40 moderate of each re-scored run: as committed (bottom beam first) and top beam first;
then the runs trained on the top-first root, and each recipe's seeds together in that order.

    python results/leaderboard_synth_10hz/beam_order/table.py   # writes table.md and table.json here
"""
from __future__ import annotations

import json
import re
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = HERE.parent / "runs"


def car(ap: dict, kind: str) -> tuple[float, list[float] | None]:
    iv = ap.get("intervals", {}).get("Car", {}).get(kind, {}).get("R40", {}).get("moderate")
    return ap["Car"][kind]["R40"]["moderate"], iv


def fmt(v: float, iv: list[float] | None) -> str:
    return f"{v:.2f}" + (f" [{iv[0]:.1f}, {iv[1]:.1f}]" if iv else "")


def main() -> None:
    rows = []
    for ev in sorted((HERE / "evals").glob("*/eval.json")):
        run = ev.parent.name
        before = json.loads((RUNS / run / "metrics.json").read_text())["ap"]
        after = json.loads(ev.read_text())["ap"]
        r = {"run": run}
        for kind in ("3d", "bev"):
            (b, bi), (a, ai) = car(before, kind), car(after, kind)
            r[kind] = {"bottom_first": b, "bottom_first_interval": bi, "top_first": a, "top_first_interval": ai,
                       "change": round(a - b, 2)}
        rows.append(r)
    lines = ["| run | Car 3D, bottom first (committed) | Car 3D, top first | change | Car BEV, bottom first | "
             "Car BEV, top first | change |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        d, b = r["3d"], r["bev"]
        lines.append(f"| `{r['run']}` | {fmt(d['bottom_first'], d['bottom_first_interval'])} | "
                     f"{fmt(d['top_first'], d['top_first_interval'])} | {d['change']:+.2f} | "
                     f"{fmt(b['bottom_first'], b['bottom_first_interval'])} | {fmt(b['top_first'], b['top_first_interval'])} "
                     f"| {b['change']:+.2f} |")
    native = _native_runs()
    lines += ["", "Trained and scored on the top-first root (their own `metrics.json`):", "",
              "| run | Car 3D | Car BEV |", "|---|---|---|"]
    lines += [f"| `{n['run']}` | {fmt(*n['3d'])} | {fmt(*n['bev'])} |" for n in native]
    seeds: dict[str, list[float]] = {}
    for r in rows:
        seeds.setdefault(_recipe(r["run"]), []).append(r["3d"]["top_first"])
    for n in native:
        seeds.setdefault(_recipe(n["run"]), []).append(n["3d"][0])
    lines += ["", "Car 3D top beam first, each recipe's seeds together (re-scored and native):", "",
              "| recipe | seeds | mean | sd |", "|---|---|---|---|"]
    for recipe, v in sorted(seeds.items()):
        sd = f"{statistics.stdev(v):.2f}" if len(v) > 1 else "-"
        lines.append(f"| `{recipe}` | {len(v)} | {statistics.mean(v):.2f} | {sd} |")
    (HERE / "table.md").write_text("\n".join(lines) + "\n")
    (HERE / "table.json").write_text(json.dumps({"rescored": rows, "native": native}, indent=1) + "\n")
    print("\n".join(lines))


def _recipe(run: str) -> str:
    return re.sub(r"_s\d+__", "_s*__", run)


def _native_runs() -> list[dict]:
    """Completed runs whose config generated their data top beam first."""
    out = []
    for m in sorted(RUNS.glob("*/metrics.json")):
        rec = json.loads(m.read_text())
        gen = ((rec.get("config") or {}).get("dataset") or {}).get("generate") or {}
        if rec.get("status") == "completed" and gen.get("beam_order") == "top_first":
            out.append({"run": m.parent.name, "3d": car(rec["ap"], "3d"), "bev": car(rec["ap"], "bev")})
    return out


if __name__ == "__main__":
    main()
