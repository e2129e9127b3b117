"""``python -m bench.export model=NAME [checkpoint=PATH] [points=FILE.bin] out=model.onnx``

Exports the detector's network to ONNX (:mod:`bench.deploy.export`: what exports, what stays in
torch and why): ``out`` is the one-graph network (voxels -> head maps; BEV -> head maps for spconv
detectors), ``<stem>.encoder/.backbone/.head.onnx`` the stage graphs, ``<stem>.json`` the manifest.
With ``verify=true`` (default) and onnxruntime installed, every graph is run on the tracing frame
and its largest difference from the torch model is printed and stored in the manifest; above
``tolerance`` the command exits 1.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import hydra
import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

from bench.configs import CONFIG_DIR
from bench.deploy.export import export_detector
from bench.deploy.runtimes import compare_with_onnxruntime
from bench.io_atomic import atomic_write_json
from bench.loop import seeding
from bench.loop.checkpoint import load_weights
from bench.loop.config import check_overrides, register_resolvers
from bench.loop.profiling import load_clouds
from models.build import build_detector

register_resolvers()


def run(cfg: DictConfig) -> dict:
    """Build, load, export and (optionally) verify; returns the manifest."""
    seeding.seed_everything(int(cfg.seed))
    model = build_detector(cfg.model)
    source = load_weights(model, str(cfg.checkpoint)) if cfg.checkpoint else f"random weights (seed {cfg.seed})"
    model = model.eval()
    synthetic = {"frames": 1, "sensor": "hdl64", "seed": int(cfg.seed)}
    # Painted detectors (SeSame) take x, y, z, r + a class one-hot: the trace frame is painted too.
    features = int(cfg.model.get("num_point_features", 4))
    clouds, frames = load_clouds(cfg.points, synthetic, list(cfg.model.point_cloud_range), features)
    out = Path(to_absolute_path(str(cfg.out)))
    manifest = export_detector(model, clouds[0], out, stages=bool(cfg.stages), opset=int(cfg.opset))
    manifest.update(weights=source, traced_on=frames)
    if cfg.verify and importlib.util.find_spec("onnxruntime") is None:
        manifest["verify"] = "skipped: onnxruntime is not installed (pip install 'lidar-bench[onnx]')"
    elif cfg.verify:
        diffs = compare_with_onnxruntime(model, out, clouds[0])
        worst = max(v for d in diffs.values() for v in d.values())
        manifest["verify"] = {"max_abs_diff": diffs, "worst": worst, "tolerance": float(cfg.tolerance),
                              "passed": worst <= float(cfg.tolerance)}
    atomic_write_json(out.with_suffix(".json"), manifest)
    return manifest


@hydra.main(version_base="1.3", config_path="../configs", config_name="export")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    m = run(cfg)
    files = ", ".join(g["file"] for g in m["graphs"].values())
    print(f"{m['model']}: wrote {files} and {Path(str(cfg.out)).with_suffix('.json').name}")
    print("runs in torch, not exported: " + "; ".join(f"{k} ({v})" for k, v in m["torch_stages"].items()))
    v = m.get("verify")
    if isinstance(v, dict):
        print(f"onnxruntime vs torch: max |diff| {v['worst']:.2e} (tolerance {v['tolerance']:.0e}) "
              f"-> {'ok' if v['passed'] else 'FAILED'}")
        if not v["passed"]:
            sys.exit(1)
    elif v:
        print(f"verify {v}")


def cli() -> None:
    problem = check_overrides(str(CONFIG_DIR), "export", sys.argv[1:])
    if problem:
        print(f"Error in the command line: {problem}", file=sys.stderr)
        sys.exit(2)
    main()


if __name__ == "__main__":
    cli()
