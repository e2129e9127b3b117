"""Is a DDP module still alive on a rank when bench.train destroys its process group? Wraps
bench.distributed.shutdown with a count of DistributedDataParallel objects in gc.get_objects()
(before and after gc.collect()), then runs bench.train's command line. Under torchrun, e.g.:

    OMP_NUM_THREADS=1 PYTHONPATH=. python -m torch.distributed.run --standalone --nproc_per_node=2 \
        results/flaky_tests/gloo_exit/ddp_probe.py model=pointpillars_cpu train=smoke dataset=synth_tiny \
        data_dir=DATA results_dir=/tmp/probe threads=1 train.max_batches_per_epoch=2 eval.bootstrap=0
"""
import gc
import sys

import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

import bench.distributed as D
import bench.loop.run as R
from bench.train import cli

_shutdown = D.shutdown


def shutdown() -> None:
    before = sum(isinstance(o, DDP) for o in gc.get_objects())
    gc.collect()
    after = sum(isinstance(o, DDP) for o in gc.get_objects())
    print(f"PROBE rank {dist.get_rank()}: DDP objects before gc {before}, after gc {after}", file=sys.stderr, flush=True)
    _shutdown()


R.D.shutdown = shutdown
cli()
