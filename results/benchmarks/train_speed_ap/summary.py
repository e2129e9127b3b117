"""Table of the equal-AP check's runs (run.sh beside this file): python results/benchmarks/train_speed_ap/summary.py"""
import glob
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent


def ap(r: dict, metric: str) -> str:
    car = (r.get("ap") or {}).get("Car") or {}
    v = car.get(metric, {}).get("R40", {}).get("moderate")
    iv = (((r.get("ap") or {}).get("intervals") or {}).get("Car") or {}).get(metric, {}).get("R40", {}).get("moderate")
    return "n/a" if v is None else f"{v:.2f}" + (f" [{iv[0]:.1f}, {iv[1]:.1f}]" if iv else "")


print("| variant | seed | status | steps | train samples/s | data wait | Car 3D R40 mod | Car BEV R40 mod |")
print("|---|---|---|---|---|---|---|---|")
for f in sorted(glob.glob(str(HERE / "*" / "runs" / "*" / "metrics.json"))):
    r = json.load(open(f))
    t = r.get("train") or {}
    sps = t.get("samples_per_s")
    wait = t.get("data_wait_fraction")
    print(f"| {Path(f).parts[-4]} | {r['seed']} | {r['status']} | {t.get('iterations', 'n/a')} | "
          f"{'n/a' if sps is None else f'{sps:.3f}'} | {'n/a' if wait is None else f'{wait:.1%}'} | "
          f"{ap(r, '3d')} | {ap(r, 'bev')} |")
