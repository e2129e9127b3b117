"""``python -m bench.synth out_dir=DIR num_frames=N sensor=hdl64|ugv32 seed=S`` (Hydra app).

Primary config: ``configs/synth.yaml``. Every key there can be overridden on the command line,
e.g. ``workers=2 write_images=true val_fraction=0.2 scene.cars=8 sensor_overrides.dropout=0.05``.
"""
from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from bench.configs import CONFIG_DIR
from bench.synth.generate import generate


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="synth")
def main(cfg: DictConfig) -> None:
    if cfg.out_dir is None:
        raise ValueError("synth: set out_dir=DIR (the KITTI root to write)")
    out = Path(hydra.utils.to_absolute_path(str(cfg.out_dir)))
    summary = generate(out, int(cfg.num_frames), sensor=str(cfg.sensor), seed=int(cfg.seed),
                       workers=None if cfg.workers is None else int(cfg.workers),
                       val_fraction=float(cfg.val_fraction), write_images=bool(cfg.write_images),
                       scene_config=OmegaConf.to_container(cfg.scene, resolve=True),
                       sensor_overrides=OmegaConf.to_container(cfg.sensor_overrides, resolve=True),
                       min_points=int(cfg.min_points), min_height_px=float(cfg.min_height_px),
                       progress=bool(cfg.progress), beam_order=str(cfg.beam_order))
    print(json.dumps({"out_dir": str(out), "frames": summary["frames"], "labels": summary["labels"],
                      "points_per_frame_mean": round(summary["points_per_frame_mean"], 1)}))


if __name__ == "__main__":
    from bench.cli_errors import run_cli

    run_cli(main)  # a clear error prints as one line
