"""The import layers of the package, kept by a test.

From the ground up (a module may import its own layer and the ones below, never one above)::

    core    bench.geometry, bench.io_atomic,   boxes, IoU, NMS, calibration; atomic files;
            bench.configs, bench.progress      where the Hydra configs lie; progress output
    parts   models (the rest)                  stage types, encoders, backbones, heads, the Detector
    detectors  models.pointpillars, ...        one package per detector, assembled from the parts
    data    bench.data                         KITTI reading and writing, datasets, augmentation
    synth   bench.synth                        the LiDAR simulator (writes KITTI-format data)
    eval    bench.eval                         metrics only: KITTI AP, recall, label files
    deploy  bench.deploy                       ONNX export and the deployment runtimes (ONNX Runtime, OpenVINO)
    loop    bench.loop, bench.distributed      training, evaluation and profiling of one detector
    study   bench.pose                         the leader-follower pose study's parts
    api     bench.api, bench.cli_errors        the Python API: train, evaluate, profile, load; one-line errors
    apps    the command lines                  python -m bench.<app>: thin wrappers over the API

Imports are read from the source (module level and inside functions alike), so a function-level
import cannot hide an upward one. Function-level imports are allowed only for optional
dependencies (spconv, the deployment runtimes, tensorboard), so that the package imports
without them.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("core", ("bench.geometry", "bench.io_atomic", "bench.configs", "bench.progress")),
    ("parts", ("models",)),
    ("detectors", ("models.pointpillars", "models.pillarbin", "models.second_lite", "models.centerpoint",
                   "models.voxelnet", "models.sesame", "models.pv_rcnn", "models.pv_rcnn_pp",
                   "models.segmentation")),
    ("data", ("bench.data",)),
    ("synth", ("bench.synth",)),
    ("eval", ("bench.eval",)),
    ("deploy", ("bench.deploy",)),
    ("loop", ("bench.loop", "bench.distributed")),
    ("study", ("bench.pose",)),
    ("api", ("bench.api", "bench.cli_errors")),
    ("apps", ("bench.train", "bench.profile", "bench.leaderboard", "bench.pose_study", "bench.export",
              "bench.eval.__main__", "bench.synth.__main__",
              "bench.deploy.compare")),
]
# The top-level package ``bench`` imports nothing of its own: it sits with the core.
EXACT = {"bench": 0}

# Imported inside functions on purpose: optional extras, or costly imports that only one
# command needs and that must not load when the package is imported.
OPTIONAL = ("spconv", "cumm", "submitit", "onnx", "onnxruntime", "openvino", "tensorboard", "torch.utils.tensorboard",
            "onnxscript", "fcntl", "torch.distributed.elastic")


def layer_of(module: str) -> int:
    """Index in LAYERS of the longest prefix that names ``module``."""
    if module in EXACT:
        return EXACT[module]
    best, best_len = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    if best < 0:
        raise KeyError(f"{module} is in no layer: add it to LAYERS in {__file__}")
    return best


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in ("bench", "models"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, inside a function) of every project import in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    up = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join(up + ([base] if base else []))
                found.append((base, child.lineno, in_function))
            visit(child, inner)

    visit(tree, False)
    return found


MODULES = _modules()


def _project(name: str) -> bool:
    return name == "bench" or name.startswith(("bench.", "models")) and name.split(".")[0] in ("bench", "models")


def test_every_module_has_a_layer():
    for module in MODULES:
        layer_of(module)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module):
    here = layer_of(module)
    upward = []
    for name, line, _ in _imports(module, MODULES[module]):
        if _project(name) and layer_of(name) > here:
            upward.append(f"{MODULES[module].relative_to(ROOT)}:{line} imports {name} "
                          f"({LAYERS[layer_of(name)][0]}) from layer {LAYERS[here][0]}")
    assert not upward, "upward imports:\n" + "\n".join(upward)


@pytest.mark.parametrize("module", [m for m in sorted(MODULES) if layer_of(m) == len(LAYERS) - 1])
def test_apps_do_not_import_apps(module):
    """A command line wraps the API; one that needs another's code needs it moved into the API."""
    other = [f"{MODULES[module].relative_to(ROOT)}:{line} imports {name}"
             for name, line, _ in _imports(module, MODULES[module])
             if _project(name) and layer_of(name) == len(LAYERS) - 1 and not name.startswith(module)]
    assert not other, "\n".join(other)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_function_level_imports_only_for_optional_dependencies(module):
    local = [f"{MODULES[module].relative_to(ROOT)}:{line} imports {name} inside a function"
             for name, line, inside in _imports(module, MODULES[module])
             if inside and not name.startswith(OPTIONAL) and name != "__future__"]
    assert not local, "\n".join(local)


def test_no_import_cycle_between_packages():
    """The packages (bench.data, bench.synth, models.heads, ...) import each other without a cycle."""
    def pkg(name: str) -> str:
        return ".".join(name.split(".")[:2])

    graph: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        if layer_of(module) == len(LAYERS) - 1:   # a command line is a leaf (bench.eval.__main__ too)
            continue
        for name, _, _ in _imports(module, path):
            if _project(name) and pkg(name) != pkg(module):
                graph.setdefault(pkg(module), set()).add(pkg(name))
    state: dict[str, int] = {}

    def walk(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(trail[trail.index(nxt):] + [nxt]))
            if nxt not in state:
                walk(nxt, trail + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            walk(node, [node])


def test_the_checker_sees_an_upward_import(tmp_path):
    """The checker itself: a function-level upward import is found."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from bench.train import cli\n")
    names = _imports("models.x", f)
    assert names == [("bench.train", 2, True)]
    assert layer_of("bench.train") > layer_of("models.x")
