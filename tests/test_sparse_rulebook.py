"""Inputs prepared ahead of the step (``train.speed.prepare_in_loader``): voxels and a sparse
encoder's rulebook planned without the network, replayed by spconv's layers. The model must be
the same bit for bit, and a plan must never stand in for other inputs."""
import copy

import pytest
import torch
from torch.utils.data import DataLoader

from bench.data.types import Batch, Sample
from bench.loop import engine
from bench.loop import train_speed as T
from bench.loop.config import config_group_key
from models.build import build_detector, compose_model
from models.encoders import sparse_rulebook
from models.encoders.sparse_rulebook import PlannedCall, plan_rulebook, replaying
from models.second_lite import build as build_second_lite


def _clouds(seed: int, n: int = 2) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
    """Clouds with a dense car-sized cluster each (so anchors match), its box and label."""
    g = torch.Generator().manual_seed(seed)
    points, boxes, labels = [], [], []
    for i in range(n):
        bg = torch.rand(3000, 4, generator=g) * torch.tensor([60.0, 60.0, 3.0, 1.0]) + torch.tensor([1.0, -30.0, -2.5, 0.0])
        c = torch.tensor([15.0 + 5 * i, 2.0 - 3 * i, -0.8])
        car = torch.cat([c + (torch.rand(800, 3, generator=g) - 0.5) * torch.tensor([3.9, 1.6, 1.5]),
                         torch.rand(800, 1, generator=g)], 1)
        points.append(torch.cat([bg, car]))
        boxes.append(torch.tensor([[*c.tolist(), 3.9, 1.6, 1.5, 0.3]]))
        labels.append(torch.tensor([0]))
    return points, boxes, labels


def _loss_and_grads(det, points, boxes, labels, voxels=None):
    det.zero_grad(set_to_none=True)
    loss = det.loss(points, boxes, labels, voxels=voxels)["loss"]
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in det.parameters() if p.grad is not None]


def test_planned_rulebook_gives_second_lite_the_same_loss_and_gradients_bit_for_bit():
    det = build_second_lite(cpu=True).train()
    points, boxes, labels = _clouds(0)
    want_loss, want_grads = _loss_and_grads(copy.deepcopy(det), points, boxes, labels)
    planned = copy.deepcopy(det)
    voxels = planned.preparer()(points)
    # conv_input + conv1 share "subm1"; each strided layer and the first subm of each level build one.
    assert len(voxels.rulebook.calls) == 8
    assert [c.geometry.subm for c in voxels.rulebook.calls] == [True, False, True, False, True, False, True, False]
    got_loss, got_grads = _loss_and_grads(planned, points, boxes, labels, voxels)
    assert torch.equal(got_loss, want_loss)
    assert len(got_grads) == len(want_grads) and all(torch.equal(a, b) for a, b in zip(got_grads, want_grads))


def test_a_plan_for_other_inputs_is_refused_not_used():
    det = build_second_lite(cpu=True).train()
    points, boxes, labels = _clouds(1)
    other = det.preparer()(_clouds(2)[0])
    voxels = det.voxelizer(points)._replace(rulebook=other.rulebook)
    with pytest.raises(RuntimeError, match=r"rulebook replay: call 1 \(subm1\) runs on other input sites"):
        det.loss(points, boxes, labels, voxels=voxels)


def test_replay_checks_the_layers_geometry_and_that_every_call_was_used():
    det = build_second_lite(cpu=True).eval()
    voxels = det.voxelizer(_clouds(3)[0])
    layers = [m for st in det.encoder._stages() for m in st.modules() if hasattr(m, "indice_key")]
    short = plan_rulebook(layers[:1], voxels.coords, voxels.batch_size, det.encoder.sparse_shape)
    with pytest.raises(RuntimeError, match=r"asked for call 2, the plan has 1"):
        det.encoder(voxels._replace(rulebook=short))
    full = det.encoder.plan(voxels)
    full.calls[3] = full.calls[5]            # a strided call where another one is expected
    with pytest.raises(RuntimeError, match=r"call 4 asks for .* the plan holds"):
        det.encoder(voxels._replace(rulebook=full))
    with pytest.raises(RuntimeError, match=r"used 0 of the plan's 8 calls"):
        with replaying(det.encoder.plan(voxels)):
            pass


def test_pillar_detectors_get_prepared_voxels_without_a_rulebook():
    det = build_detector(compose_model("pointpillars_cpu")).train()
    points, boxes, labels = _clouds(4)
    voxels = det.preparer()(points)
    assert voxels.rulebook is None
    want, _ = _loss_and_grads(copy.deepcopy(det), points, boxes, labels)
    got, _ = _loss_and_grads(det, points, boxes, labels, voxels)
    assert torch.equal(got, want)


def test_the_preparer_voxelizes_in_the_mode_asked_whatever_the_detectors():
    det = build_second_lite(cpu=True).eval()
    prep = det.preparer()
    assert prep.voxelizer.training and not det.voxelizer.training
    assert not det.preparer(training=False).voxelizer.training


def test_prepared_batches_cross_the_loader_worker_and_train_the_same_step():
    """The loop's path: PreparingCollate in a worker process, the batch's voxels into the loss."""
    points, boxes, labels = _clouds(5)
    samples = [Sample(f"{i:06d}", p, b, lab, torch.zeros(1, dtype=torch.long))
               for i, (p, b, lab) in enumerate(zip(points, boxes, labels))]
    det = build_second_lite(cpu=True).train()
    loader = DataLoader(samples, batch_size=2, num_workers=1, collate_fn=engine.PreparingCollate(det.preparer()))
    (batch,) = list(loader)
    assert batch.voxels is not None and len(batch.voxels.rulebook.calls) == 8
    inputs = engine.loss_inputs(det, batch)
    assert len(inputs) == 4 and inputs[3] is batch.voxels
    want, _ = _loss_and_grads(copy.deepcopy(det), points, boxes, labels)
    got, _ = _loss_and_grads(det, *inputs)
    assert torch.equal(got, want)
    with pytest.raises(ValueError, match="trains on the CPU only, not on cuda"):
        batch.to("cuda")


def test_prepare_in_loader_is_an_option_of_train_speed_off_where_it_cannot_act():
    opts = T.SpeedOptions.from_config({"prepare_in_loader": True})
    assert opts.prepare_in_loader and opts.label == "prepare_in_loader"
    assert opts.as_dict()["prepare_in_loader"] is True
    det = build_second_lite(cpu=True)
    assert T.apply(copy.deepcopy(det), opts, "cpu").prepare_in_loader
    assert not T.apply(copy.deepcopy(det), opts, "cuda").prepare_in_loader
    assert not T.apply(torch.nn.Linear(2, 2), opts, "cpu").prepare_in_loader     # no preparer
    auto = T.SpeedOptions.from_config({"bf16_stages": "auto", "prepare_in_loader": True})
    assert auto.auto_bf16 and auto.prepare_in_loader
    with pytest.raises(ValueError, match="prepare_in_loader"):
        T.SpeedOptions.from_config({"prepare_in_loader_typo": True})


def test_prepare_in_loader_leaves_the_config_key_alone():
    """Same arithmetic, so a run keeps its key (resume, the leaderboard's seeds) either way."""
    cfg = {"model": {"name": "m"}, "train": {"epochs": 2, "speed": {"bf16_stages": [], "prepare_in_loader": False}}}
    on = copy.deepcopy(cfg)
    on["train"]["speed"]["prepare_in_loader"] = True
    older = copy.deepcopy(cfg)
    del older["train"]["speed"]["prepare_in_loader"]
    assert config_group_key(cfg) == config_group_key(on) == config_group_key(older)
    bf16 = copy.deepcopy(cfg)
    bf16["train"]["speed"]["bf16_stages"] = ["backbone"]
    assert config_group_key(bf16) != config_group_key(cfg)


def test_batch_without_prepared_voxels_gives_the_three_loss_inputs():
    b = Batch(["0"], [torch.zeros(1, 4)], [torch.zeros(0, 7)], [torch.zeros(0, dtype=torch.long)])
    assert len(engine.loss_inputs(torch.nn.Linear(1, 1), b)) == 3


def test_the_step_benchmark_steps_a_prepare_variant_on_prepared_batches_and_reports_the_preparation():
    """bench.profile mode=train with ``{prepare_in_loader: true}``: the variant's step starts
    from prepared inputs (so the option is not a silent no-op there) and the preparation, now
    data loading, is reported beside the step."""
    points, boxes, labels = _clouds(6)
    batch = Batch(["0", "1"], points, boxes, labels)
    det = build_second_lite(cpu=True)
    seen = []
    det.encoder.register_forward_pre_hook(lambda m, args: seen.append(args[0].rulebook is not None))
    res = T.benchmark(det, [batch], {"base": T.SpeedOptions(), "prep": T.SpeedOptions(prepare_in_loader=True)},
                      rounds=1, steps=1, batch_size=2, warmup=0)
    assert "prepare_s_median" in res["variants"]["prep"] and "prepare_s_median" not in res["variants"]["base"]
    assert res["variants"]["prep"]["prepare_s_median"] > 0
    assert sorted(seen) == [False, True]      # deep copies share the hook: one step of each variant


def _spconv_tables(det, voxels):
    """spconv's own (2, K, V_in) pair tables for the planned calls, computed afresh."""
    from spconv.core import ConvAlgo

    out = []
    for c in det.encoder.plan(voxels).calls:
        g = c.geometry
        out.append(sparse_rulebook._original_get_indice_pairs(
            c.indices, voxels.batch_size, list(c.spatial_shape), ConvAlgo.Native, list(g.kernel_size),
            list(g.stride), list(g.padding), list(g.dilation), list(g.output_padding), g.subm, False))
    return out


def test_compact_pairs_rebuild_spconvs_tables_exactly_and_cross_a_worker_smaller():
    det = build_second_lite(cpu=True).train()
    voxels = det.voxelizer(_clouds(7)[0])
    book = det.encoder.plan(voxels)
    tables = _spconv_tables(det, voxels)
    for call, (out_ids, pairs, num) in zip(book.calls, tables):
        assert torch.equal(call.pairs(), pairs) and torch.equal(call.out_indices, out_ids)
        assert torch.equal(call.pair_num, num)
        stored = num[: len(num) // 2] if call.geometry.subm else num     # the mirrored half is derived
        assert call.valid_pairs.shape == (2, int(stored.sum()))
    # The submanifold tables (half of them mirrored, the centre the identity) and the strided
    # ones alike: what crosses the worker is a fraction of spconv's tables.
    assert sum(c.valid_pairs.numel() for c in book.calls) < 0.5 * sum(t[1].numel() for t in tables)


def test_a_pair_layout_it_cannot_rebuild_is_refused_by_name(monkeypatch):
    det = build_second_lite(cpu=True).train()
    voxels = det.voxelizer(_clouds(8)[0])
    out_ids, pairs, num = _spconv_tables(det, voxels)[1]          # a strided (non-submanifold) call
    call = det.encoder.plan(voxels).calls[1]
    odd = pairs.clone()
    odd[0, -1, -1] = 0                                             # something where spconv pads with -1
    monkeypatch.setattr(sparse_rulebook, "_layouts_checked", set())
    with pytest.raises(RuntimeError, match="not laid out as .* train without train.speed.prepare_in_loader"):
        PlannedCall.compact(call.geometry, call.spatial_shape, call.indices, out_ids, odd, num)
    assert PlannedCall.compact(call.geometry, call.spatial_shape, call.indices, out_ids, pairs, num) is not None
