"""CpuSyncBatchNorm: two gloo processes holding half a batch each match one process holding it all."""
from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from bench.distributed import CpuSyncBatchNorm, exit_process, sync_batchnorm


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 1, 1))


def _worker(rank: int, port: int, x: torch.Tensor, out: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    torch.set_num_threads(1)
    net = sync_batchnorm(_net(), "cpu")
    part = x.chunk(2)[rank]
    # mean over the local half; DDP-style averaging of gradients over 2 ranks = mean over all
    net(part).mean().backward()
    grads = torch.cat([p.grad.flatten() for p in net.parameters()])
    dist.all_reduce(grads)
    grads /= 2
    if rank == 0:
        bn = net[1]
        out["grads"] = grads
        out["running_mean"] = bn.running_mean.clone()
        out["running_var"] = bn.running_var.clone()
    dist.destroy_process_group()
    exit_process(0)  # as bench.train's ranks end: without the teardown where gloo may abort


def test_cpu_sync_batchnorm_matches_one_process():
    torch.manual_seed(1)
    x = torch.randn(4, 3, 6, 5)
    ref = _net()
    ref(x).mean().backward()
    ref_grads = torch.cat([p.grad.flatten() for p in ref.parameters()])

    with mp.Manager() as manager:
        out = manager.dict()
        mp.spawn(_worker, args=(_free_port(), x, out), nprocs=2, join=True)
        got = dict(out)
    assert torch.allclose(got["grads"], ref_grads, atol=1e-6, rtol=1e-5)
    assert torch.allclose(got["running_mean"], ref[1].running_mean, atol=1e-6)
    assert torch.allclose(got["running_var"], ref[1].running_var, atol=1e-5)


def test_conversion_keeps_parameters_and_is_plain_bn_outside_a_group():
    net = _net()
    with torch.no_grad():
        net[1].weight.fill_(2.0)
    conv = sync_batchnorm(net, "cpu")
    assert isinstance(conv[1], CpuSyncBatchNorm)
    assert torch.equal(conv[1].weight, torch.full((4,), 2.0))
    x = torch.randn(2, 3, 4, 4)
    plain = _net()
    with torch.no_grad():
        plain[1].weight.fill_(2.0)
    assert torch.allclose(conv(x), plain(x), atol=1e-6)
