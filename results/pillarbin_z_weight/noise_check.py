"""The leaderboard's noise check between Pillar-Bin's 20-epoch seeds with z loss weight 1
(results/leaderboard_synth_10hz) and 2 (this folder), between weight 2 and the other
detectors' 20-epoch rows there, and between weight 2 at 20 epochs and its 40-epoch cap there: the runs live in two results folders, so `python -m
bench.leaderboard` (one folder) does not pair them. Uses the leaderboard's own
grouping, statistics and noise rule (bench.loop.leaderboard). Run from the repository root:

    python results/pillarbin_z_weight/noise_check.py > results/pillarbin_z_weight/noise_check.txt
"""
from __future__ import annotations

from pathlib import Path

from bench.loop import leaderboard as L

BOARD, HERE = Path("results/leaderboard_synth_10hz"), Path("results/pillarbin_z_weight")
MAIN = {"cls": "Car", "metric": "3d", "difficulty": "moderate"}
OTHERS = ("second_lite_cpu", "centerpoint_cpu", "voxelnet_cpu", "pointpillars_cpu")


def _group(folder: Path, model: str, extra: str, label: str, epochs: int = 20) -> L.Group:
    """The leaderboard's group (runs sharing a config hash) of ``model``'s recipe capped at
    ``epochs`` on the top-first root in ``folder``; ``extra``: an override its label must also hold."""
    done, _ = L.load_runs(folder)
    (group,) = [g for g in L.group_runs(done) if g.label.startswith(f"{model}@")
                and f"train.max_epochs={epochs}" in g.label and g.label.endswith("[top_first]") and extra in g.label]
    group.label = label
    return group


def groups() -> list[L.Group]:
    return [_group(BOARD, "pillarbin_cpu", "", f"pillarbin_cpu, z loss weight 1 ({BOARD})"),
            _group(HERE, "pillarbin_cpu", "loss_weights.z=2.0", f"pillarbin_cpu, z loss weight 2 ({HERE})"),
            # Weight 2 became the default (configs/model/head/bin.yaml), so the 40-epoch runs name no override.
            _group(BOARD, "pillarbin_cpu", "", f"pillarbin_cpu, z loss weight 2, 40-epoch cap ({BOARD})", epochs=40),
            *[_group(BOARD, m, "", f"{m} ({BOARD})") for m in OTHERS]]


def main() -> None:
    gs = groups()
    for g in gs[:3]:
        for metric in ("3d", "bev"):
            s = L.ap_stat(g, "Car", metric, "R40", "moderate")
            print(f"{g.label}: seeds {g.seeds}, Car {metric} R40 moderate {s.text()}")
    for g in gs[:3]:
        per_seed = {int(r["seed"]): round(r["ap"]["Car"]["3d"]["R40"]["moderate"], 2) for r in g.runs}
        print(f"{g.label}: Car 3d per seed {dict(sorted(per_seed.items()))}")
    print()
    table = L.noise_table(gs, MAIN, "R40")
    print(L._md(table[table["A"].str.contains("z loss weight") | table["B"].str.contains("z loss weight")]))


if __name__ == "__main__":
    main()
