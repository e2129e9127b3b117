"""spconv rulebooks computed ahead of the network, and replayed by its layers.

A sparse convolution on spconv's CPU ("native") path first builds its rulebook
(``spconv.pytorch.ops.get_indice_pairs``: for each kernel offset, which input site feeds which
output site), then gathers, multiplies and scatters. The rulebook depends only on the voxel
coordinates and the layers' geometry, not on any weight, yet spconv builds it inside the
forward, on one thread, in the training step's critical path: 11-20 % of SECOND-lite's CPU step
(``docs/training_speed.md``). :func:`plan_rulebook` computes the same calls ahead, e.g. in a
DataLoader worker while the network trains on the previous batch, and :func:`replaying` hands
them to the layers in the order they ask: inside it ``get_indice_pairs`` returns the planned
result after checking that the layer asks for exactly the planned call (same geometry, same
input sites), and raises otherwise, so a plan can never silently stand in for another input.

spconv has no public way to pass a non-submanifold layer its pairs (a reused ``indice_key`` is
refused for it), hence the replay sits where spconv asks for them; like the CPU shims of
:mod:`models.encoders.spconv_shim`, it changes nothing outside ``with replaying(...)``.
"""
from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Sequence

import torch
from torch import Tensor

_installed = False
_active: contextvars.ContextVar["_Replay | None"] = contextvars.ContextVar("sparse_rulebook_replay", default=None)


@dataclass(frozen=True)
class LayerGeometry:
    """What a rulebook depends on besides the input sites: one sparse convolution's geometry."""

    kernel_size: tuple[int, ...]
    stride: tuple[int, ...]
    padding: tuple[int, ...]
    dilation: tuple[int, ...]
    output_padding: tuple[int, ...]
    subm: bool
    indice_key: str | None

    @staticmethod
    def of(layer: Any) -> "LayerGeometry":
        """The geometry of an ``spconv.pytorch`` convolution (refused by name where the plan
        would not follow spconv: transposed, inverse and 1x1 convolutions build no rulebook or
        another one)."""
        if layer.transposed or layer.inverse or layer.conv1x1:
            raise ValueError(f"plan_rulebook: {type(layer).__name__}(indice_key={layer.indice_key!r}) is transposed, "
                             f"inverse or 1x1; only (submanifold) sparse convolutions are planned")
        return LayerGeometry(tuple(layer.kernel_size), tuple(layer.stride), tuple(layer.padding),
                             tuple(layer.dilation), tuple(layer.output_padding), bool(layer.subm), layer.indice_key)


@dataclass
class PlannedCall:
    """One ``get_indice_pairs`` call: its geometry, its input sites (V_in, 4) int32 and its
    result, output sites (V_out, 4) and pair counts (K,), with the pairs kept compact.

    spconv returns the pairs as a (2, K, V_in) table whose row k holds offset k's pairs in its
    first ``pair_num[k]`` columns and -1 after them (a submanifold layer fills its second half
    and centre from the first, below). Most of it is padding, which a loader worker would copy
    through shared memory with every batch; ``valid_pairs`` (2, P) keeps the valid columns
    only, offset after offset (for a submanifold layer only those of its first K // 2 offsets,
    the rest being derived from them), and :meth:`pairs` rebuilds spconv's table when the layer
    asks.
    """

    geometry: LayerGeometry
    spatial_shape: tuple[int, ...]
    indices: Tensor
    out_indices: Tensor
    valid_pairs: Tensor
    pair_num: Tensor

    @classmethod
    def compact(cls, geometry: LayerGeometry, spatial_shape: tuple[int, ...], indices: Tensor, out_indices: Tensor,
                pairs: Tensor, pair_num: Tensor) -> "PlannedCall":
        """The call with spconv's pair table ``pairs`` (2, K, V_in) kept compact. The first
        table of each (kind, kernel) in a process is rebuilt and compared with spconv's: a
        spconv whose layout differs is refused by name, never replayed wrong."""
        counts = pair_num.tolist()[:_stored_offsets(geometry.subm, pairs.shape[1])]
        valid = torch.cat([pairs[:, k, :n] for k, n in enumerate(counts)], dim=1)
        call = cls(geometry, spatial_shape, indices, out_indices, valid, pair_num)
        kind = (geometry.subm, pairs.shape[1])
        if kind not in _layouts_checked:
            if not torch.equal(call.pairs(), pairs):
                raise RuntimeError(f"plan_rulebook: this spconv's index pairs for a {'submanifold' if geometry.subm else 'sparse'} "
                                   f"convolution of {pairs.shape[1]} offsets are not laid out as "
                                   f"models/encoders/sparse_rulebook.py rebuilds them; train without "
                                   f"train.speed.prepare_in_loader")
            _layouts_checked.add(kind)
        return call

    def pairs(self) -> Tensor:
        """spconv's (2, K, V_in) int32 pair table. A submanifold layer's pairs are symmetric:
        spconv counts only the first K // 2 offsets, puts each one's pairs, rows swapped, at the
        mirrored offset K - 1 - k, and the identity at the centre. (One slice copy an offset.)"""
        n_off, n_in = len(self.pair_num), len(self.indices)
        table = torch.full((2, n_off, n_in), -1, dtype=self.valid_pairs.dtype)
        start = 0
        for k, n in enumerate(self.pair_num.tolist()[:_stored_offsets(self.geometry.subm, n_off)]):
            table[:, k, :n] = self.valid_pairs[:, start:start + n]
            if self.geometry.subm:
                table[:, n_off - 1 - k, :n] = self.valid_pairs[[1, 0], start:start + n]
            start += n
        if self.geometry.subm:
            table[:, n_off // 2] = torch.arange(n_in, dtype=table.dtype)
        return table


def _stored_offsets(subm: bool, n_offsets: int) -> int:
    """How many leading offsets' pairs :class:`PlannedCall` keeps: a submanifold layer's other
    offsets mirror these (and its centre is the identity)."""
    return n_offsets // 2 if subm else n_offsets


_layouts_checked: set[tuple[bool, int]] = set()


@dataclass
class Rulebook:
    """The rulebook calls of one batch through a chain of sparse convolutions, in call order.

    ``indices`` (V, 4) int32 (batch, z, y, x) are the first layer's input sites (the replay's
    first check compares the encoder's coordinates with them).
    """

    indices: Tensor
    batch_size: int
    calls: list[PlannedCall] = field(default_factory=list)


def plan_rulebook(layers: Iterable[Any], coords: Tensor, batch_size: int, spatial_shape: Sequence[int]) -> Rulebook:
    """The ``get_indice_pairs`` calls that ``layers`` (spconv convolutions, in the order the
    forward runs them, each feeding the next) make on input sites ``coords`` (V, 4).

    As spconv's forward: a submanifold layer whose ``indice_key`` an earlier layer already
    built reuses those pairs (no call); a strided layer's output sites are the next input.
    """
    from spconv.core import ConvAlgo
    from spconv.pytorch import ops

    indices = coords.int().contiguous()
    book = Rulebook(indices, int(batch_size))
    shape, built = [int(s) for s in spatial_shape], set()
    for layer in layers:
        g = LayerGeometry.of(layer)
        if g.subm and g.indice_key is not None and g.indice_key in built:
            continue
        out_ids, pairs, num = _original_get_indice_pairs(
            indices, book.batch_size, shape, ConvAlgo.Native, list(g.kernel_size), list(g.stride), list(g.padding),
            list(g.dilation), list(g.output_padding), g.subm, False)
        book.calls.append(PlannedCall.compact(g, tuple(shape), indices, out_ids, pairs, num))
        if g.indice_key is not None:
            built.add(g.indice_key)
        if not g.subm:
            shape = ops.get_conv_output_size(shape, list(g.kernel_size), list(g.stride), list(g.padding),
                                             list(g.dilation))
            indices = out_ids
    return book


@dataclass
class _Replay:
    book: Rulebook
    next: int = 0

    def take(self, indices: Tensor, batch_size: int, spatial_shape: Sequence[int], ksize: Sequence[int],
             stride: Sequence[int], padding: Sequence[int], dilation: Sequence[int], out_padding: Sequence[int],
             subm: bool) -> tuple[Tensor, Tensor, Tensor]:
        k = self.next
        if k >= len(self.book.calls):
            raise RuntimeError(f"rulebook replay: the forward asked for call {k + 1}, the plan has "
                               f"{len(self.book.calls)}")
        c, g = self.book.calls[k], self.book.calls[k].geometry
        asked = (tuple(ksize), tuple(stride), tuple(padding), tuple(dilation), tuple(out_padding), bool(subm),
                 tuple(int(s) for s in spatial_shape), int(batch_size))
        planned = (g.kernel_size, g.stride, g.padding, g.dilation, g.output_padding, g.subm, c.spatial_shape,
                   self.book.batch_size)
        if asked != planned:
            raise RuntimeError(f"rulebook replay: call {k + 1} asks for (kernel, stride, padding, dilation, "
                               f"output padding, subm, shape, batch) {asked}, the plan holds {planned}")
        if not _same_sites(indices, c.indices):
            raise RuntimeError(f"rulebook replay: call {k + 1} ({g.indice_key}) runs on other input sites "
                               f"({tuple(indices.shape)}) than the plan's ({tuple(c.indices.shape)})")
        self.next += 1
        return c.out_indices, c.pairs(), c.pair_num


def _same_sites(a: Tensor, b: Tensor) -> bool:
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    return (a.data_ptr() == b.data_ptr() and a.stride() == b.stride()) or torch.equal(a, b)


@contextlib.contextmanager
def replaying(book: Rulebook | None) -> Iterator[None]:
    """Within the block, spconv's layers get ``book``'s calls instead of building their own
    (``None``: nothing changes); every planned call must be asked for, in order."""
    if book is None:
        yield
        return
    install_rulebook_replay()
    replay = _Replay(book)
    token = _active.set(replay)
    try:
        yield
    finally:
        _active.reset(token)
    if replay.next != len(book.calls):
        raise RuntimeError(f"rulebook replay: the forward used {replay.next} of the plan's {len(book.calls)} calls")


def _original_get_indice_pairs(*args: Any, **kwargs: Any) -> Any:
    from spconv.pytorch import ops

    return getattr(ops.get_indice_pairs, "__wrapped__", ops.get_indice_pairs)(*args, **kwargs)


def install_rulebook_replay() -> None:
    """Route ``spconv.pytorch.ops.get_indice_pairs`` through the active replay, if any; idempotent."""
    global _installed
    if _installed:
        return
    from spconv.pytorch import ops

    original = ops.get_indice_pairs

    def get_indice_pairs(indices: Tensor, batch_size: int, spatial_shape: Sequence[int], algo: Any,
                         ksize: Sequence[int], stride: Sequence[int], padding: Sequence[int], dilation: Sequence[int],
                         out_padding: Sequence[int], subm: bool = False, transpose: bool = False,
                         num_out_act_bound: int = -1) -> Any:
        replay = _active.get()
        if replay is None:
            return original(indices, batch_size, spatial_shape, algo, ksize, stride, padding, dilation,
                            out_padding, subm, transpose, num_out_act_bound)
        if transpose or num_out_act_bound != -1:
            raise RuntimeError("rulebook replay: transposed or bounded calls are not planned")
        return replay.take(indices, batch_size, spatial_shape, ksize, stride, padding, dilation, out_padding, subm)

    get_indice_pairs.__wrapped__ = original  # type: ignore[attr-defined]
    ops.get_indice_pairs = get_indice_pairs
    _installed = True
