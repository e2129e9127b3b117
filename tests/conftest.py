"""Fixtures shared by the test files: the real KITTI sample frames.

The frames are not part of the repository: they lie in ``../shared/kitti_samples`` relative to
its root, a KITTI root holding frame 000134 (split ``val``, ``training/velodyne_reduced``,
``label_2``, ``calib``, ``image_2``) and frame 000002 (split ``test``). A test that needs them
asks for one of these fixtures and is skipped, with the path it looked at, where they are absent.
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import bench.configs  # noqa: F401  (registers the resolvers the configs use, for tests composing them)

REPO = Path(__file__).resolve().parents[1]
KITTI_SAMPLES = REPO.parent / "shared" / "kitti_samples"
FRAME_134 = KITTI_SAMPLES / "training" / "velodyne_reduced" / "000134.bin"


def _require(path: Path) -> Path:
    """``path`` if it exists, else skip the calling test saying where the samples were looked for."""
    if not path.exists():
        pytest.skip(f"real KITTI frames not found at {path} (see ../shared/kitti_samples/README.md)")
    return path


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The KITTI root of the shared sample frames (``ImageSets/``, ``training/``, ``testing/``)."""
    return _require(KITTI_SAMPLES / "training").parent


@pytest.fixture(scope="session")
def kitti_frame_file() -> Path:
    """``training/velodyne_reduced/000134.bin`` of the shared samples: float32 (x, y, z, r) rows."""
    return _require(FRAME_134)


@pytest.fixture
def kitti_points(kitti_frame_file: Path) -> torch.Tensor:
    """Frame 000134's points, (N, 4) float32 x, y, z, reflectance; a fresh tensor for each test,
    so a test that changes it in place cannot change another's input."""
    return torch.from_numpy(np.fromfile(kitti_frame_file, dtype=np.float32).reshape(-1, 4))


def in_fresh_process(test):
    """Run ``test`` in a new pytest process. For tests that load OpenVINO into the process:
    after a long session of torch (and spconv) work in one process it crashed with a segfault
    there (seen in the full suite, never when its file ran alone)."""
    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        if os.environ.get("BENCH_TEST_CHILD") == "1":
            return test(*args, **kwargs)
        node = os.environ["PYTEST_CURRENT_TEST"].rsplit(" ", 1)[0]
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", node],
                              env={**os.environ, "BENCH_TEST_CHILD": "1"}, cwd=REPO, capture_output=True,
                              text=True, timeout=600)
        if "1 skipped" in proc.stdout and proc.returncode == 0:
            pytest.skip(proc.stdout.strip().splitlines()[-1])
        assert proc.returncode == 0 and "1 passed" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-2000:]
    return wrapper


@pytest.fixture
def one_thread():
    """torch on one intra-op thread for the test, restored after: tiny tensors run fastest so
    and do not fight the other jobs on a shared machine for its cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
