"""Count the sites where spconv 2.3.8's CPU convolutions differ from a dense conv3d, with and
without models/encoders/spconv_shim.py's one-thread guard, at 1 and 2 torch threads.

    python results/spconv_cpu_race/race.py > results/spconv_cpu_race/race.txt

Per case: 20 seeded random grids (6 x 8 x 8, 30 % occupied, 3 -> 4 channels); a site is wrong when
its output (or the gradient of an input voxel) differs from the dense reference by more than 1e-4.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import spconv.pytorch as spconv
from spconv.pytorch import ops

from models.encoders import spconv_shim

CASES = {"SubMConv3d": (True, (1, 1, 1), (1, 1, 1)), "SparseConv3d pad 1": (False, (1, 1, 1), (1, 1, 1)),
         "SparseConv3d pad (0,1,1)": (False, (0, 1, 1), (1, 1, 1)), "SparseConv3d stride (2,1,1)": (False, (1, 1, 1), (2, 1, 1))}


def wrong_sites(subm: bool, pad: tuple, stride: tuple, seed: int) -> tuple[int, int]:
    """(wrong output sites, wrong input-gradient voxels) of one random case."""
    shape = [6, 8, 8]
    g = torch.Generator().manual_seed(seed)
    dense = (torch.rand(1, 3, *shape, generator=g) < 0.3).float() * torch.randn(1, 3, *shape, generator=g)
    occ = dense.abs().sum(1)[0] > 0
    idx = torch.cat([torch.zeros(int(occ.sum()), 1, dtype=torch.int32), occ.nonzero().int()], 1)
    feats = dense[0][:, occ].T.contiguous().requires_grad_(True)
    torch.manual_seed(seed)
    conv = spconv.SubMConv3d(3, 4, 3, bias=False) if subm else \
        spconv.SparseConv3d(3, 4, 3, stride=stride, padding=pad, bias=False)
    out = conv(spconv.SparseConvTensor(feats, idx, shape, 1)).dense()
    ref_in = dense.clone().requires_grad_(True)
    ref = F.conv3d(ref_in, conv.weight.detach().permute(0, 4, 1, 2, 3), stride=stride, padding=pad)
    if subm:
        ref = ref * occ
    up = torch.randn(ref.shape, generator=g)
    (out * up).sum().backward()
    (ref * up).sum().backward()
    bad_out = int(((out - ref).abs().amax(1) > 1e-4).sum())
    bad_grad = int(((feats.grad - ref_in.grad[0][:, occ].T).abs().amax(1) > 1e-4).sum())
    return bad_out, bad_grad


def main() -> None:
    spconv_shim._guarded = True                # keep the thread guard off for the first half
    spconv_shim.apply_spconv_cpu_shim()        # the CPU-backward patch, needed in both halves
    raw = (ops.indice_conv, ops.indice_conv_backward)
    print(f"torch {torch.__version__}, spconv {__import__('spconv').__version__}; wrong output sites / wrong "
          f"input-gradient voxels over 20 seeds")
    for guarded in (False, True):
        if guarded:
            ops.indice_conv, ops.indice_conv_backward = (spconv_shim._one_thread_on_cpu(f) for f in raw)
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for name, (subm, pad, stride) in CASES.items():
                counts = [wrong_sites(subm, pad, stride, s) for s in range(20)]
                print(f"guard={'on ' if guarded else 'off'} threads={threads} {name:28s} "
                      f"outputs {sum(c[0] for c in counts):4d}  input grads {sum(c[1] for c in counts):4d}")


if __name__ == "__main__":
    main()
