"""The commands that README.md, results/README.md and docs/*.md show in their ``bash`` blocks:
each one's Hydra config composes, so a renamed config group, option or key fails here instead of
in a reader's shell. Placeholders (``...``, ``<run dir>``, ``[key=VALUE]``, ``a|b``) are left
out of the overrides; a sweep (``-m ... seed=0,1,2``) is checked with its first value."""
from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", REPO / "results" / "README.md", *sorted((REPO / "docs").glob("*.md"))]
APPS = {"bench.train": "train", "bench.eval": "eval", "bench.profile": "profile",
        "bench.leaderboard": "leaderboard", "bench.pose_study": "pose_study", "bench.synth": "synth"}
BASH_BLOCK = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)
COMMAND = re.compile(r"-m (bench(?:\.\w+)+)(.*)")


def _overrides(args: str) -> list[str]:
    """The concrete ``key=value`` overrides of a command line's arguments (comments cut off)."""
    out = []
    for tok in shlex.split(args, comments=True):
        if "=" not in tok or tok.startswith(("-", "[")) or re.search(r"\.\.\.|<|\|", tok):
            continue
        key, value = tok.split("=", 1)
        if "," in value and not value.startswith(("[", "'")):
            value = value.split(",")[0]
        out.append(f"{key}={value}")
    return out


def documented_commands() -> list[tuple[str, str, list[str]]]:
    """(file:line, Hydra app, overrides) of every ``python -m bench.X`` / ``torchrun -m bench.X``."""
    found = []
    for path in DOCS:
        text = path.read_text()
        for block in BASH_BLOCK.finditer(text):
            first_line = text.count("\n", 0, block.start(1)) + 1
            for i, line in enumerate(block.group(1).replace("\\\n", " \n").splitlines()):
                m = COMMAND.search(line)
                if m and m.group(1) in APPS:
                    where = f"{path.relative_to(REPO)}:{first_line + i}"
                    found.append((where, APPS[m.group(1)], _overrides(m.group(2))))
    return found


COMMANDS = documented_commands()


def test_the_docs_show_every_app() -> None:
    assert {app for _, app, _ in COMMANDS} == set(APPS.values())


@pytest.mark.parametrize("where, app, overrides", COMMANDS, ids=[w for w, _, _ in COMMANDS])
def test_documented_command_composes(where: str, app: str, overrides: list[str]) -> None:
    slurm_missing = importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None
    if "hydra/launcher=slurm" in overrides and slurm_missing:
        pytest.skip("hydra-submitit-launcher not installed (pip install -e '.[slurm]')")
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        compose(config_name=app, overrides=overrides)
