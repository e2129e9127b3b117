"""A 2-rank gloo job of ~20 lines that shows the abort at exit (run it under torchrun; see README.md).

MODE (environment) picks how the rank ends after four DDP steps, an all_gather_object and an
all_reduce:
  plain    destroy_process_group() with the DDP module still alive, then a normal exit
  noddp    the same without DDP (only the collectives)
  del      delete the DDP module and optimizer and gc.collect() before destroy_process_group()
  barrier  a barrier before destroy_process_group()
  exit     destroy_process_group(), then os._exit(0) (what bench.distributed.run_rank does)
"""
import gc
import os
import sys
from datetime import timedelta

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP

dist.init_process_group("gloo", timeout=timedelta(seconds=60))
torch.set_num_threads(1)
mode = os.environ.get("MODE", "plain")
net = torch.nn.Sequential(torch.nn.Linear(8, 8), torch.nn.BatchNorm1d(8), torch.nn.Linear(8, 1))
m = DDP(net, find_unused_parameters=True) if mode != "noddp" else None
if m is not None:
    opt = torch.optim.SGD(m.parameters(), 0.1)
    for _ in range(4):
        loss = m(torch.randn(4, 8)).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
out = [None, None]
dist.all_gather_object(out, {"r": dist.get_rank()})
t = torch.tensor([1])
dist.all_reduce(t)
if mode == "del":
    del m, opt
    gc.collect()
if mode == "barrier":
    dist.barrier()
dist.destroy_process_group()
if mode == "exit":
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
