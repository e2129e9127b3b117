"""``pip install .`` without ``-e`` gives working commands: the configs ship inside the wheel."""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def test_the_wheel_alone_runs_a_command_outside_the_clone(tmp_path):
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(wheels), str(REPO)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr[-3000:]
    (wheel,) = wheels.glob("lidar_bench-*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    shipped = {p for p in zipfile.ZipFile(wheel).namelist() if p.endswith(".yaml")}
    in_repo = {str(p.relative_to(REPO)) for p in (REPO / "bench" / "configs").rglob("*.yaml")}
    assert shipped == in_repo

    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    where = subprocess.run([sys.executable, "-c", "import bench, models; print(bench.__file__, models.__file__)"],
                           cwd=cwd, env=env, capture_output=True, text=True, timeout=60)
    assert where.stdout.split() == [str(site / "bench" / "__init__.py"), str(site / "models" / "__init__.py")]
    run = subprocess.run([sys.executable, "-m", "bench.profile", "model=pillarbin_cpu", "synthetic.frames=1",
                          "warmup=0", "iterations=1", "threads=1", f"results_dir={cwd / 'r'}"],
                         cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert (cwd / "r" / "profile" / "profile_pillarbin_cpu_cpu_fp32" / "profile.json").is_file()
