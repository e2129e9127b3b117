"""spconv's CPU convolutions with two torch threads, through models/encoders/spconv_shim.py's
thread guard, equal a dense conv3d (outputs and input gradients). Unguarded, spconv 2.3.8 gets a
few sites a call wrong at two threads (results/spconv_cpu_race/race.txt)."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

spconv = pytest.importorskip("spconv.pytorch", reason="spconv not installed (pip install -e '.[spconv]')")
from models.encoders import spconv_shim  # noqa: E402  (after the skip when spconv is absent)


@pytest.fixture
def two_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("subm, pad, stride", [(True, 1, 1), (False, 1, 1), (False, (0, 1, 1), 1), (False, 1, (2, 1, 1))])
def test_guarded_spconv_equals_dense_conv3d_with_two_threads(two_threads, subm, pad, stride):
    spconv_shim.apply_spconv_cpu_shim()
    assert spconv_shim.thread_guard_applied()
    shape = [6, 8, 8]
    for seed in range(20):
        g = torch.Generator().manual_seed(seed)
        dense = (torch.rand(1, 3, *shape, generator=g) < 0.3).float() * torch.randn(1, 3, *shape, generator=g)
        occ = dense.abs().sum(1)[0] > 0
        idx = torch.cat([torch.zeros(int(occ.sum()), 1, dtype=torch.int32), occ.nonzero().int()], 1)
        feats = dense[0][:, occ].T.contiguous().requires_grad_(True)
        conv = spconv.SubMConv3d(3, 4, 3, bias=False) if subm else \
            spconv.SparseConv3d(3, 4, 3, stride=stride, padding=pad, bias=False)
        out = conv(spconv.SparseConvTensor(feats, idx, shape, 1)).dense()
        ref_in = dense.clone().requires_grad_(True)
        ref = F.conv3d(ref_in, conv.weight.detach().permute(0, 4, 1, 2, 3), stride=stride, padding=pad)
        ref = ref * occ if subm else ref
        torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5, msg=f"seed {seed}")
        up = torch.randn(ref.shape, generator=g)
        (out * up).sum().backward()
        (ref * up).sum().backward()
        torch.testing.assert_close(feats.grad, ref_in.grad[0][:, occ].T, atol=1e-5, rtol=1e-5, msg=f"seed {seed}")
