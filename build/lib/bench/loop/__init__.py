"""The parts of the one training and evaluation loop (:mod:`bench.train` composes them).

Each part is a function or small class with explicit arguments (no global config), so a
rank-aware wrapper (torchrun DDP) can reuse them:

* :mod:`bench.loop.seeding` - seeds, per-epoch generators, DataLoader worker seeding;
* :mod:`bench.loop.checkpoint` - atomic checkpoints, the ``latest.json`` pointer, resume;
* :mod:`bench.loop.signals` - SIGINT/SIGTERM turned into a clean "checkpoint and stop";
* :mod:`bench.loop.memory` - peak CPU RSS (psutil sampler) and CUDA peaks;
* :mod:`bench.loop.timing` - batch-1 latency, per-stage breakdown, parameters and FLOPs;
* :mod:`bench.loop.engine` - build detector / data / optimiser, train one epoch, predict;
* :mod:`bench.loop.evaluate` - KITTI AP, RoI recall, prediction files, PR curves of a val pass;
* :mod:`bench.loop.metrics` - the ``metrics.json`` schema and its writer;
* :mod:`bench.loop.curve` - learning curves (``eval.every``), best checkpoint, the plateau rule;
* :mod:`bench.loop.config` - run names, the seed-independent configuration key, key checks;
* :mod:`bench.loop.plots` - precision-recall curves and BEV pictures.

Atomic writes live in :mod:`bench.io_atomic` (the one home for them).
"""
