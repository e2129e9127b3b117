"""Per-seed differences between the two arms of results/road_plane (planes - none), from each
run's metrics.json: Car 3D and BEV AP_R40 moderate, their mean, sd, a paired t test and a sign
test (two-sided p values from scipy.stats).

usage: python results/road_plane/paired.py [RUNS_DIR]      (default results/road_plane/runs)
"""
from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from scipy import stats


def _arms(runs: Path) -> dict[str, dict[int, dict]]:
    arms: dict[str, dict[int, dict]] = {"true": {}, "false": {}}
    for path in sorted(runs.glob("*/metrics.json")):
        m = json.loads(path.read_text())
        if m.get("status") != "completed":
            continue
        arm = str(m["config"]["dataset"]["gt_sampling"]["use_road_plane"]).lower()
        arms[arm][int(m["seed"])] = m["ap"]["Car"]
    return arms


def main(runs: Path) -> None:
    arms = _arms(runs)
    seeds = sorted(set(arms["true"]) & set(arms["false"]))
    for metric in ("3d", "bev"):
        d = [arms["true"][s][metric]["R40"]["moderate"] - arms["false"][s][metric]["R40"]["moderate"] for s in seeds]
        rows = ", ".join(f"seed {s}: {arms['true'][s][metric]['R40']['moderate']:.2f} - "
                         f"{arms['false'][s][metric]['R40']['moderate']:.2f} = {x:+.2f}" for s, x in zip(seeds, d))
        mean, sd = statistics.fmean(d), statistics.stdev(d) if len(d) > 1 else float("nan")
        t = stats.ttest_1samp(d, 0.0)
        positive = sum(x > 0 for x in d)
        sign_p = stats.binomtest(positive, len(d), 0.5).pvalue
        print(f"Car {metric} R40 moderate, planes - none: {rows}; mean {mean:+.2f}, sd {sd:.2f}, "
              f"paired t {t.statistic:.2f} ({len(d) - 1} df, p {t.pvalue:.3f}), "
              f"{positive} of {len(d)} seeds positive (sign test p {sign_p:.3f})")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("results/road_plane/runs"))
