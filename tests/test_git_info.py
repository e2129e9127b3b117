"""metrics.json's ``git`` block: ``dirty`` says the code differs from the commit, not that a run
rewrote results/ (every run in progress does)."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from bench.loop.metrics import git_info

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.org", *args], cwd=repo,
                          check=True, capture_output=True, text=True).stdout


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    (tmp_path / "results" / "run").mkdir(parents=True)
    (tmp_path / "bench").mkdir()
    (tmp_path / "results" / "run" / "metrics.json").write_text("{}\n")
    (tmp_path / "bench" / "loop.py").write_text("x = 1\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-qm", "init")
    return tmp_path


def test_a_clean_checkout_is_not_dirty(repo: Path) -> None:
    info = git_info(repo)
    assert info["commit"] == _git(repo, "rev-parse", "HEAD").strip()
    assert info["dirty"] is False and info["dirty_paths"] == []


def test_results_rewritten_by_a_run_do_not_make_the_code_dirty(repo: Path) -> None:
    (repo / "results" / "run" / "metrics.json").write_text('{"status": "running"}\n')
    (repo / "results" / "new_run").mkdir()
    (repo / "results" / "new_run" / "metrics.json").write_text("{}\n")   # untracked
    assert git_info(repo)["dirty"] is False


def test_changed_code_is_dirty_and_named(repo: Path) -> None:
    (repo / "results" / "run" / "metrics.json").write_text('{"status": "running"}\n')
    (repo / "bench" / "loop.py").write_text("x = 2\n")
    info = git_info(repo)
    assert info["dirty"] is True
    assert info["dirty_paths"] == ["bench/loop.py"]


def test_outside_a_repository_everything_is_unknown(tmp_path: Path) -> None:
    assert git_info(tmp_path) == {"commit": None, "dirty": None, "dirty_paths": None}
