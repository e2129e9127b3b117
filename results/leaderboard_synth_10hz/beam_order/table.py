"""Car AP_R40 moderate of each re-scored run: as committed (bottom beam first) and top beam first.

    python results/leaderboard_synth_10hz/beam_order/table.py   # writes table.md and table.json here
"""
from __future__ import annotations

import json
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
    (HERE / "table.md").write_text("\n".join(lines) + "\n")
    (HERE / "table.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
