"""Seeds and generators that make a run reproducible and resumable on CPU.

Every epoch draws its randomness from ``(seed, epoch)`` alone: the shuffle order, the DataLoader
workers' base seed (hence augmentation) and the main process's torch / numpy / random state
(hence train-time voxel sampling) are reset at each epoch start. A run resumed at an epoch
boundary therefore replays exactly what an uninterrupted run would have done; a run resumed in
the middle of an epoch additionally restores the RNG states saved with the checkpoint.
"""
from __future__ import annotations

import random
import signal
from typing import Any

import numpy as np
import torch

_EPOCH_STRIDE = 1_000_003  # a prime, so (seed, epoch) pairs never collide for epoch < stride


def epoch_seed(seed: int, epoch: int) -> int:
    """The seed of epoch ``epoch`` (0-based) of a run seeded ``seed``."""
    return (int(seed) * _EPOCH_STRIDE + int(epoch)) % (2**63 - 1)


def seed_everything(seed: int) -> None:
    """Seed python ``random``, numpy's legacy global RNG and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def make_deterministic(device: str) -> None:
    """Ask torch for deterministic kernels.

    On CPU the kernels used here are deterministic for a fixed thread count; on CUDA some
    (scatter-add, index_put with accumulate) are not, so there we only warn (``warn_only``) and
    document that CUDA runs are seeded but not bit-reproducible.
    """
    torch.use_deterministic_algorithms(True, warn_only=True)
    if device.startswith("cuda"):
        torch.backends.cudnn.benchmark = False


def epoch_generator(seed: int, epoch: int) -> torch.Generator:
    """The generator a DataLoader of epoch ``epoch`` shuffles with and seeds its workers from."""
    return torch.Generator().manual_seed(epoch_seed(seed, epoch))


def worker_init_fn(worker_id: int) -> None:
    """DataLoader worker start: seed numpy and ``random`` from torch's per-worker seed (base seed
    from the epoch generator + worker id) and ignore SIGINT and SIGTERM.

    Ctrl-C, ``kill -TERM -<pgid>``, ``docker stop`` or a batch scheduler's pre-emption signal
    reach every process of the group; a worker that died of it would make the main process's
    next batch fail before it could checkpoint. Ignoring them leaves the stop to the main
    process, which finishes its step, checkpoints and shuts the workers down (they also exit on
    their own when the main process is gone: torch's worker watchdog)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


def rng_state() -> dict[str, Any]:
    """The main process's RNG states (saved in mid-epoch checkpoints)."""
    state: dict[str, Any] = {"python": random.getstate(), "numpy": np.random.get_state(),
                             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
