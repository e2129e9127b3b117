"""``python -m bench.profile``: memory and speed blocks without training, weights from a checkpoint."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bench.loop import checkpoint as ckpt
from bench.loop.checkpoint import load_weights
from bench.loop.timing import cpu_flags, cpu_isa, cpuinfo, device_name, has_bf16_units, measure_speed
from models.build import build_detector, compose_model

REPO = Path(__file__).resolve().parents[1]


def _tiny_model(seed: int):
    torch.manual_seed(seed)
    return build_detector(compose_model("pointpillars_cpu"))


def test_load_weights_strict_from_our_checkpoint_and_a_bare_state_dict(tmp_path: Path) -> None:
    a, b = _tiny_model(1), _tiny_model(2)
    ckpt.save(tmp_path, {"model": a.state_dict()}, ckpt.Position(1, 0, 1))
    load_weights(b, str(ckpt.latest(tmp_path)))
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    bad = {**a.state_dict(), "extra.weight": torch.zeros(1)}
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(RuntimeError, match="extra.weight"):
        load_weights(b, str(tmp_path / "bad.pt"))
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_weights(b, str(tmp_path / "nope.pt"))


def test_speed_block_stages_and_flops() -> None:
    model = _tiny_model(0).eval()
    cloud = torch.rand(3000, 4) * torch.tensor([60.0, 60.0, 3.0, 1.0]) - torch.tensor([0.0, 30.0, 2.0, 0.0])
    s = measure_speed(model, [cloud], "cpu", warmup=1, iterations=3)
    assert set(s["stages_ms"]) == {"voxelize", "encode", "backbone", "head", "postprocess"}
    assert s["latency_ms"]["p90"] >= s["latency_ms"]["median"] > 0 and s["fps"] == pytest.approx(1000 / s["latency_ms"]["median"])
    assert s["flops_per_frame"] > 1e8 and s["params"] == sum(p.numel() for p in model.parameters())
    assert model.training is False


def test_device_name_says_the_cpu_vector_isa() -> None:
    """Two CPUs with one model name ("AMD EPYC") but AVX2 against AVX-512 step at different
    speeds: the name a timing carries says which; the bf16 units are named from the flags."""
    isa = torch.backends.cpu.get_cpu_capability()
    assert device_name("cpu").endswith(f"torch threads, {cpu_isa(_cpu_flags())})")
    info = cpuinfo()
    if info is not None and "cpu family" in info:   # x86 Linux: the generation is named too
        assert f", family {info['cpu family']} model {info['model']} (" in device_name("cpu")
    assert cpu_isa(set()) == isa
    assert cpu_isa({"avx512_bf16", "amx_tile", "sse2"}) == f"{isa} + AVX512-BF16 + AMX"
    assert (cpu_flags() or set()) == _cpu_flags()
    assert has_bf16_units({"avx512_bf16"}) and has_bf16_units({"amx_tile", "avx2"})
    assert not has_bf16_units({"avx2", "avx512f", "avx512_vnni"})


def _cpu_flags() -> set[str]:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return set()
    return next((set(line.split(":", 1)[1].split()) for line in lines if line.startswith("flags")), set())


def test_cli_profiles_a_real_frame_into_its_run_folder(tmp_path: Path, kitti_frame_file: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "bench.profile", "model=pointpillars_cpu", f"points={kitti_frame_file}",
                           "device=cpu", "warmup=1", "iterations=2", f"results_dir={tmp_path / 'results'}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "results" / "profile" / "profile_pointpillars_cpu_cpu_fp32" / "profile.json"
    rec = json.loads(out.read_text())
    assert rec["frames"]["points_per_frame"] == [19097] and rec["checkpoint"].startswith("random weights")
    assert rec["speed"]["fast_path"] is True and rec["speed"]["precision"] == "fp32"
    assert rec["memory"]["inference"]["cpu_rss_peak_mb"] > 0 and rec["memory"]["inference"]["cuda_allocated_peak_mb"] is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]
    bad = subprocess.run([sys.executable, "-m", "bench.profile", "precision=fp8", f"results_dir={tmp_path / 'r2'}",
                          f"points={kitti_frame_file}"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "fp32, bf16" in bad.stderr


def test_peak_memory_sees_a_child_and_lists_children_once_a_second(monkeypatch) -> None:
    """PeakMemory counts a child process's RSS, and lists the children (a scan of every process on
    the machine) once per ``children_every_s``, not at every 10 ms sample."""
    import subprocess
    import sys
    import time

    import psutil

    from bench.loop.memory import PeakMemory

    calls = []
    real = psutil.Process.children
    monkeypatch.setattr(psutil.Process, "children", lambda self, **kw: calls.append(1) or real(self, **kw))
    child = subprocess.Popen([sys.executable, "-c", "import time; b = bytearray(300 << 20); time.sleep(3)"])
    try:
        with PeakMemory(children_every_s=0.5) as mem:
            time.sleep(1.6)
    finally:
        child.kill()
    assert mem.as_dict()["cpu_children_rss_peak_mb"] > 250
    assert 3 <= len(calls) <= 6     # t=0, 0.5, 1.0, 1.5 (+ the final one at exit), not ~160
