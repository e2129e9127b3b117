"""The embedded default dataset: find it, or generate it once, with no download and no manual step.

``ensure_dataset(cfg.dataset)`` returns the dataset root. When the root holds no dataset and
the dataset config has a ``generate:`` block (configs/dataset/synth.yaml does), the synthetic
dataset is generated with ``bench.synth.generate(out_dir=..., **generate)`` (or with the
function the block's ``_target_`` names, e.g. configs/dataset/ugv_leader.yaml) into a temporary
sibling folder that is renamed onto the root only when complete, so an interrupted generation
never leaves a half dataset behind (the next run simply generates again).

Generation is explicit: it writes only into ``dataset.cache_root`` (the config's cache folder, which
``dataset.root`` defaults to), says where and how much, and a ``dataset.root`` that does not exist
is an error naming it. An existing generated root is checked against the ``generate:`` block
(:mod:`bench.data.generated`): one made with other parameters is an error saying what differs.
"""
from __future__ import annotations

import contextlib
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterator, Mapping

from hydra.utils import call, to_absolute_path
from omegaconf import OmegaConf

from bench.data.generated import check_generated, describe, write_record
from bench.data.kitti import split_folder

log = logging.getLogger(__name__)


class DatasetNotFoundError(FileNotFoundError):
    """A dataset root that holds no dataset and cannot be generated."""


@contextlib.contextmanager
def file_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if needed), so that parallel runs (a
    Hydra multirun on a fresh machine) build a shared artefact once while the others wait."""
    import fcntl

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    return cfg.get(key, default) if isinstance(cfg, Mapping) or hasattr(cfg, "get") else getattr(cfg, key, default)


def resolve_root(root: str | os.PathLike) -> Path:
    """An absolute root: relative paths are taken from Hydra's original working directory (or
    the current one outside Hydra)."""
    return Path(to_absolute_path(str(root)))


def missing_parts(root: Path, splits: tuple[str, ...], velodyne_dir: str) -> list[str]:
    """What a KITTI root lacks for ``splits``: ImageSets/<split>.txt and the split's
    ``<velodyne_dir>/`` and ``calib/`` folders (and ``label_2/`` outside the test split)."""
    missing = []
    for split in splits:
        if not (root / "ImageSets" / f"{split}.txt").is_file():
            missing.append(f"ImageSets/{split}.txt")
        folder = split_folder(split)
        needed = [velodyne_dir, "calib"] + ([] if split == "test" else ["label_2"])
        missing += [f"{folder}/{d}/" for d in needed if not (root / folder / d).is_dir()]
    return sorted(set(missing))


def ensure_dataset(dataset_cfg: Any) -> Path:
    """The root of the configured dataset, generating the default synthetic one when absent.

    Args:
        dataset_cfg: the ``dataset`` node (DictConfig or mapping) with ``root``, ``velodyne_dir``,
            ``train_split``/``val_split`` and, for generated datasets, ``generate`` (keyword
            arguments of ``bench.synth.generate`` besides ``out_dir``).
    Raises:
        DatasetNotFoundError: the root is absent and there is no ``generate`` block (the message
            names the path and the command that generates the default), or the root exists but
            lacks part of the KITTI layout (the message lists what).
    """
    root = resolve_root(_get(dataset_cfg, "root"))
    velodyne_dir = _get(dataset_cfg, "velodyne_dir", "velodyne")
    splits = tuple(dict.fromkeys(s for s in (_get(dataset_cfg, "train_split", "train"),
                                             _get(dataset_cfg, "val_split", "val")) if s))
    generate = _get(dataset_cfg, "generate")
    if root.exists():
        missing = missing_parts(root, splits, velodyne_dir)
        if missing:
            raise DatasetNotFoundError(f"dataset root {root} exists but lacks {', '.join(missing)}; "
                                       f"a KITTI root has ImageSets/ and training/{velodyne_dir}, calib, label_2")
        if generate:
            check_generated(root, dict(_to_plain(generate)))
        return root
    if not generate:
        raise DatasetNotFoundError(_not_found_message(root))
    check_generation_asked(dataset_cfg, root)
    with file_lock(root.parent / f".{root.name}.lock"):
        if not root.exists():   # another process may have generated it while we waited
            _generate_atomically(root, dict(_to_plain(generate)))
    return root


def _not_found_message(root: Path) -> str:
    """Where real KITTI goes, and (apart) the synthetic default: never 'generate into kitti/'."""
    return (f"dataset root {root} does not exist. For real KITTI, download the 3D object benchmark "
            f"(velodyne, label_2, calib, image_2) and put or link it there as {root}/ImageSets/"
            f"{{train,val}}.txt and {root}/training/..., or set dataset.root=<your KITTI root>. "
            f"For the embedded synthetic default use dataset=synth (generated under data_dir on first use); "
            f"a synthetic root of your own: python -m bench.synth out_dir=data/my_synth num_frames=800")


def check_generation_asked(dataset_cfg: Any, root: Path) -> None:
    """Generate only where the config caches generated data (``dataset.cache_root``): a root the
    user typed that does not exist is a typo until they say otherwise, not a place to fill.

    A config without ``cache_root`` (a plain mapping from Python naming root and generate) asks
    for generation into its root explicitly.
    """
    cache_root = _get(dataset_cfg, "cache_root")
    if cache_root is None or resolve_root(cache_root) == root:
        return
    raise DatasetNotFoundError(
        f"dataset root {root} does not exist (dataset.root). Fix the path; or, to generate the "
        f"synthetic dataset there, set dataset.cache_root={root} instead of dataset.root (the default "
        f"cache is {resolve_root(cache_root)})")


def _to_plain(node: Any) -> Mapping[str, Any]:
    if OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]
    return node


def _generate_atomically(root: Path, generate: dict[str, Any]) -> None:
    """Run the generator into ``.<root>.tmp-*`` beside ``root`` and rename it onto ``root``.

    The generator is ``generate['_target_']`` (e.g. ``bench.synth.generate``), called through
    Hydra with ``out_dir=`` and the block's other keys: the data layer names no generator itself.
    """
    if "_target_" not in generate:
        raise KeyError(f"dataset.generate for {root} names no generator: add "
                       f"`_target_: bench.synth.generate` (or another function taking out_dir=) to the block")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    log.warning("generating the synthetic dataset (%s) into %s; later runs with the same dataset "
                "config reuse it", describe(generate), root)
    try:
        call(generate, out_dir=str(tmp))
        write_record(tmp, generate)
        try:
            os.rename(tmp, root)
        except OSError:
            if not root.exists():
                raise
            # Another process generated the same dataset first; same config, same data: keep theirs.
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
