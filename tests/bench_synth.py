"""Speed of the simulator (pytest-benchmark; run with ``--benchmark-enable`` to time).

Targets: one hdl64 frame (~130k rays) <= 0.3 s on one core; 1,000 frames
<= 5 min on a 2-core machine (measured by the README's command, not here: too long for tests).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.synth.generate import generate, simulate_frame
from bench.synth.sensors import get_sensor


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.benchmark(group="synth-frame")
@pytest.mark.parametrize("sensor", ["hdl64", "ugv32"])
def test_simulate_one_frame(benchmark, sensor):
    preset = get_sensor(sensor)
    counter = iter(range(10**6))
    frame = benchmark(lambda: simulate_frame(next(counter), preset, seed=0))
    assert len(frame.scan.points) > 0.5 * preset.n_rays * 0.5
    assert np.isfinite(frame.scan.points).all()


@pytest.mark.benchmark(group="synth-write")
def test_generate_frames_in_process(benchmark, tmp_path):
    summary = benchmark.pedantic(generate, args=(tmp_path / "root", 4), kwargs=dict(workers=1, progress=False),
                                 rounds=1, iterations=1)
    assert summary["frames"] == 4 and summary["labels"]
