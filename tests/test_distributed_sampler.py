"""The loop's sampler split among ranks (bench.loop.engine.EpochSampler) and the batch-size rule."""
from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bench.distributed import DistContext
from bench.loop.engine import EpochSampler
from bench.loop.run import per_rank_batch


@given(n=st.integers(1, 60), world=st.integers(2, 4), per_rank=st.integers(1, 4), epoch=st.integers(0, 3))
def test_rank_batches_make_up_the_single_process_batch(n: int, world: int, per_rank: int, epoch: int) -> None:
    one = EpochSampler(n, seed=7, epoch=epoch, shuffle=True).order
    ranks = [EpochSampler(n, seed=7, epoch=epoch, shuffle=True, rank=r, world_size=world).order for r in range(world)]
    assert len({len(r) for r in ranks}) == 1, "every rank runs the same number of batches"
    big = per_rank * world
    for b in range(n // big):  # full global batches: the same frames, whatever the split
        glob = sorted(one[b * big:(b + 1) * big])
        split = sorted(i for r in ranks for i in r[b * per_rank:(b + 1) * per_rank])
        assert glob == split


@given(n=st.integers(1, 30), world=st.integers(2, 4), limit=st.one_of(st.none(), st.integers(1, 30)))
def test_val_shards_cover_every_frame_once_after_dedup(n: int, world: int, limit: int | None) -> None:
    want = list(range(n))[:limit]
    shards = [EpochSampler(n, 0, 0, shuffle=False, rank=r, world_size=world, limit=limit).order for r in range(world)]
    assert len({len(s) for s in shards}) == 1
    assert sorted(set(i for s in shards for i in s)) == want
    assert sum(map(len, shards)) - len(want) < world  # padding repeats fewer than world frames


def test_mid_epoch_start_skips_this_ranks_done_frames() -> None:
    full = EpochSampler(20, 3, 1, True, rank=1, world_size=2).order
    assert EpochSampler(20, 3, 1, True, start=4, rank=1, world_size=2).order == full[4:]


def test_global_batch_must_divide_among_ranks() -> None:
    assert per_rank_batch(4, DistContext(rank=0, world_size=2)) == 2
    with pytest.raises(ValueError, match="train.batch_size=3 is the global batch.*2 ranks"):
        per_rank_batch(3, DistContext(rank=0, world_size=2))
