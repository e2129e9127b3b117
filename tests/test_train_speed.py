"""Training-speed pieces: batched and windowed anchor assignment (same targets as the dense
frame-by-frame one), the
``train.speed`` options (CPU bf16 autocast, channels-last) and the interleaved benchmark."""
from __future__ import annotations

import math

import pytest
import torch

from bench.loop import train_speed as T
from models.heads.anchor_targets import assign_targets, assign_targets_batch, assign_targets_local, nearest_bev_iou
from tests.test_anchor_head import GRID, RANGE, make_head, random_boxes


def _per_frame(head, boxes, labels):
    out = [assign_targets(head.anchors, head.anchor_class, head.matched, head.unmatched, b, lb, head.coder,
                          nearest_bev_iou) for b, lb in zip(boxes, labels)]
    return [torch.stack([getattr(t, k) for t in out]) for k in ("labels", "gt_index", "reg_targets")]


@pytest.mark.parametrize("counts", [[7, 0, 3, 12], [1], [0, 0], [5, 5]])
def test_batched_assignment_equals_frame_by_frame(counts):
    head = make_head()
    gen = torch.Generator().manual_seed(sum(counts) + len(counts))
    frames = [random_boxes(n, gen) for n in counts]
    # A box that duplicates another (ties for the best anchor) and one of a class without anchors.
    if counts[0] >= 2:
        frames[0][0][1] = frames[0][0][0]
        frames[0][1][1] = frames[0][1][0]
    boxes, labels = [f[0] for f in frames], [f[1] for f in frames]
    got = assign_targets_batch(head.anchors, head.anchor_class, head.matched, head.unmatched, boxes, labels,
                               head.coder, head.anchor_footprints)
    want = _per_frame(head, boxes, labels)
    assert torch.equal(got.labels, want[0])
    assert torch.equal(got.gt_index, want[1])
    assert torch.equal(got.reg_targets, want[2])
    assert (got.labels > 0).sum() >= sum(counts)  # every box has a (forced) positive anchor


@pytest.mark.parametrize("seed,count", [(0, 1), (1, 9), (2, 30), (3, 0)])
def test_local_assignment_equals_dense(seed, count):
    """Only the anchors near each box are compared with it; the targets must equal the dense
    assignment's bit for bit, for boxes at any yaw, across and beyond the grid's edges, of a
    class without anchors, and duplicated (ties)."""
    head = make_head()
    gen = torch.Generator().manual_seed(seed)
    boxes, labels = random_boxes(count, gen)
    if count >= 9:
        boxes[1], labels[1] = boxes[0], labels[0]                        # a tie for every anchor
        boxes[2, :2] = torch.tensor([RANGE[0] - 0.5, RANGE[1] + 0.3])   # across a corner
        boxes[3, :2] = torch.tensor([RANGE[3] + 0.2, 0.0])              # centre beyond the edge
        boxes[4, :2] = torch.tensor([RANGE[3] + 30.0, 0.0])             # wholly outside
        boxes[5, 6] = math.pi / 4                                        # the snapping boundary
        boxes[6, 3:5] = torch.tensor([12.0, 2.5])                        # a bus: a wide window
        labels[7] = 3                                                    # no anchors of this class
    want = assign_targets(head.anchors, head.anchor_class, head.matched, head.unmatched, boxes, labels,
                          head.coder, nearest_bev_iou)
    got = assign_targets_local(head.anchors, head.anchor_class, head.matched, head.unmatched, boxes, labels,
                               head.coder, (GRID.height, GRID.width), head.anchor_footprints)
    assert torch.equal(got.labels, want.labels)
    assert torch.equal(got.gt_index, want.gt_index)
    assert torch.equal(got.reg_targets, want.reg_targets)
    if count:
        assert (got.labels > 0).any() and (got.labels == -1).any()      # the case is not trivial


def test_head_uses_the_batched_assignment_with_the_same_loss():
    head = make_head()
    gen = torch.Generator().manual_seed(3)
    frames = [random_boxes(n, gen) for n in (4, 9)]
    boxes, labels = [f[0] for f in frames], [f[1] for f in frames]
    x = torch.randn(2, 8, GRID.height, GRID.width, generator=gen)
    out = head(x)
    head.batch_targets = True   # the batched path
    fast = head.loss(out, boxes, labels)
    head.batch_targets = False  # the per-frame (windowed) path, the default
    slow = head.loss(out, boxes, labels)
    for k in ("loss_cls", "loss_loc", "loss_dir", "num_pos"):
        torch.testing.assert_close(fast[k], slow[k], rtol=1e-6, atol=1e-7)


def test_options_from_config_reject_bad_keys():
    assert T.SpeedOptions.from_config(None) == T.SpeedOptions()
    # a config without train.speed gets what configs/train/cpu.yaml sets: everything off
    assert T.SpeedOptions() == T.SpeedOptions.from_config({"bf16_stages": [], "channels_last": False,
                                                           "batch_targets": False})
    assert T.SpeedOptions.from_config({"batch_targets": True}).label == "batch_targets"
    o = T.SpeedOptions.from_config({"bf16_stages": ["backbone"], "channels_last": True})
    assert o.label == "bf16[backbone],channels_last"
    with pytest.raises(ValueError, match=r"train.speed.bf16_stages.*unknown stage\(s\) \['neck'\]"):
        T.SpeedOptions.from_config({"bf16_stages": ["neck"]})
    with pytest.raises(ValueError, match=r"train.speed: unknown key\(s\) \['bf16'\]"):
        T.SpeedOptions.from_config({"bf16": True})


@pytest.fixture(scope="module")
def tiny_detector():
    from models.build import build_detector, compose_model

    cfg = compose_model("pointpillars_cpu", [f"model.point_cloud_range=[0,{RANGE[1]},-3,{RANGE[3]},{RANGE[4]},1]"])
    torch.manual_seed(0)
    return build_detector(cfg)


def _cloud(gen: torch.Generator, n: int = 3000) -> torch.Tensor:
    lo, hi = torch.tensor([0.0, RANGE[1], -2.5, 0.0]), torch.tensor([RANGE[3], RANGE[4], 0.5, 1.0])
    return lo + (hi - lo) * torch.rand(n, 4, generator=gen)


def test_speed_options_train_in_bf16_and_leave_eval_alone(tiny_detector):
    import copy

    gen = torch.Generator().manual_seed(1)
    pts = [_cloud(gen), _cloud(gen)]
    boxes, labels = zip(*[random_boxes(3, gen) for _ in pts])
    plain, fast = copy.deepcopy(tiny_detector).train(), copy.deepcopy(tiny_detector).train()
    eff = T.apply(fast, T.SpeedOptions(("backbone",), channels_last=True), "cpu")
    assert eff.bf16_stages == ("backbone",)
    seen = {}
    fast.backbone.register_forward_hook(lambda m, i, o: seen.update(dtype=o.dtype, cl=i[0].is_contiguous(
        memory_format=torch.channels_last)))
    lf, lp = fast.loss(pts, boxes, labels), plain.loss(pts, boxes, labels)
    assert seen == {"dtype": torch.bfloat16, "cl": True}
    assert lf["loss"].dtype == torch.float32 and math.isfinite(float(lf["loss"].detach()))
    # bf16 rounds (8-bit mantissa), so the losses differ a little, never by much.
    assert abs(float(lf["loss"].detach()) - float(lp["loss"])) < 0.05 * float(lp["loss"])
    lf["loss"].backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in fast.parameters())
    fast.eval(), plain.eval()
    with torch.no_grad():
        torch.testing.assert_close(fast(pts).cls, plain(pts).cls)  # eval: float32, unchanged
    assert T.apply(copy.deepcopy(tiny_detector), T.SpeedOptions(("backbone",)), "cuda") == T.SpeedOptions()


def test_benchmark_interleaves_and_reports_ratios(tiny_detector):
    from bench.data.types import Batch

    gen = torch.Generator().manual_seed(2)
    batch = Batch(points=[_cloud(gen)], boxes=[random_boxes(2, gen)[0]], labels=[torch.tensor([0, 1])],
                  frame_ids=["0"])
    r = T.benchmark(tiny_detector, [batch], {"base": T.SpeedOptions(), "bf16": T.SpeedOptions(("backbone",))},
                    rounds=2, steps=1, batch_size=1, warmup=0)
    assert r["baseline"] == "base" and set(r["variants"]) == {"base", "bf16"}
    v = r["variants"]["bf16"]
    assert len(v["round_medians_s"]) == 2 and v["steps"] == 2 and v["samples_per_s"] > 0
    assert r["variants"]["base"]["speedup_vs_baseline"]["median"] == 1.0
    assert v["speedup_vs_baseline"]["per_round"] == [b / x for b, x in zip(
        r["variants"]["base"]["round_medians_s"], v["round_medians_s"])]


def test_profile_train_mode_runs_end_to_end(tmp_path):
    """``bench.profile mode=train`` as the committed benchmark script calls it (a tiny set, one
    round): builds the detector and dataset through the loop's own builders and writes its JSON."""
    from bench.api import profile

    rec = profile(["mode=train", "model=pointpillars_cpu", "dataset=synth_tiny",
                              f"data_dir={tmp_path / 'data'}", "train_bench.batch_size=1",
                              "train_bench.batches=1", "train_bench.rounds=1", "train_bench.steps=1",
                              "train_bench.variants={default: {}, batch_targets: {batch_targets: true}}"],
                  out_dir=tmp_path / "out")
    assert (tmp_path / "out" / "train_speed.json").exists()
    assert {"default", "batch_targets"} <= set(rec["variants"]) and rec["model"] == "pointpillars_cpu"
    assert all(v["samples_per_s"] > 0 for v in rec["variants"].values())
    assert rec["device"] == "cpu" and "logical cores" in rec["device_name"]   # the record names its machine
    mem = rec["memory"]["train_all_variants"]
    assert mem["cpu_rss_peak_mb"] >= mem["cpu_rss_start_mb"] > 0 and mem["cuda_allocated_peak_mb"] is None


def test_profile_train_mode_refuses_a_device_it_cannot_use(tmp_path):
    """``device=cuda`` on a machine without CUDA is an error naming the device; until 2026-12-25
    mode=train ignored ``device`` and timed the CPU under a GPU run's name."""
    import torch

    from bench.api import profile

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal is for machines without it")
    with pytest.raises(ValueError, match="device=cuda but torch sees no CUDA device"):
        profile(["mode=train", "model=pointpillars_cpu", "dataset=synth_tiny", "device=cuda",
                 f"data_dir={tmp_path / 'data'}", "train_bench.batches=1", "train_bench.rounds=1",
                 "train_bench.variants={default: {}}"], out_dir=tmp_path / "out")


def test_bf16_auto_is_parsed_and_must_be_resolved_before_use(tiny_detector):
    import copy

    o = T.SpeedOptions.from_config({"bf16_stages": "auto", "channels_last": True})
    assert o.auto_bf16 and o.bf16_stages == () and o.channels_last and o.label == "bf16[auto],channels_last"
    with pytest.raises(ValueError, match="bf16_stages='fast': a list of stages"):
        T.SpeedOptions.from_config({"bf16_stages": "fast"})
    with pytest.raises(ValueError, match="resolve_auto"):
        T.apply(copy.deepcopy(tiny_detector), o, "cpu")


def _one_batch(seed: int = 3):
    from bench.data.types import Batch

    gen = torch.Generator().manual_seed(seed)
    return [Batch(points=[_cloud(gen)], boxes=[random_boxes(2, gen)[0]], labels=[torch.tensor([0, 1])],
                  frame_ids=["0"])]


@pytest.mark.parametrize("speedup,chosen", [(1.25, True), (1.05, False), (0.2, False)])
def test_bf16_auto_takes_bf16_only_when_measured_faster(tiny_detector, monkeypatch, speedup, chosen):
    seen = {}

    def fake_benchmark(model, batches, variants, **kw):
        seen.update(variants=variants, rounds=kw["rounds"])
        return {"variants": {"fp32": {"step_s_median": 1.0, "speedup_vs_baseline": {"median": 1.0, "per_round": [1.0]}},
                             "bf16": {"step_s_median": 1 / speedup,
                                      "speedup_vs_baseline": {"median": speedup, "per_round": [speedup]}}}}

    monkeypatch.setattr(T, "benchmark", fake_benchmark)
    auto = T.SpeedOptions(batch_targets=True, auto_bf16=True)
    got, rec = T.resolve_auto(tiny_detector, _one_batch, auto, "cpu", flags={"avx512_bf16"})
    assert seen["variants"] == {"fp32": T.SpeedOptions(batch_targets=True),
                                "bf16": T.SpeedOptions(("backbone",), batch_targets=True)}
    assert rec["measured"] and rec["chose_bf16"] is chosen and rec["speedup_median"] == speedup
    assert got == (T.SpeedOptions(("backbone",), batch_targets=True) if chosen else T.SpeedOptions(batch_targets=True))
    assert not got.auto_bf16


def test_bf16_auto_measures_on_copies_and_skips_where_bf16_cannot_apply(tiny_detector):
    before = {k: v.clone() for k, v in tiny_detector.state_dict().items()}
    got, rec = T.resolve_auto(tiny_detector, _one_batch, T.SpeedOptions(auto_bf16=True), "cpu", rounds=1, steps=1,
                              flags={"amx_tile"})
    assert rec["measured"] and set(rec["step_s_median"]) == {"fp32", "bf16"} and len(rec["speedup_per_round"]) == 1
    assert got.bf16_stages == (("backbone",) if rec["chose_bf16"] else ())
    assert all(torch.equal(v, tiny_detector.state_dict()[k]) for k, v in before.items())   # the model is untouched

    def no_batches():
        raise AssertionError("nothing to measure on CUDA: no batch may be read")

    got, rec = T.resolve_auto(tiny_detector, no_batches, T.SpeedOptions(auto_bf16=True), "cuda")
    assert got == T.SpeedOptions() and rec["measured"] is False and "CUDA" in rec["reason"]


def test_bf16_auto_gives_float32_unmeasured_on_a_cpu_without_bf16_units(tiny_detector, monkeypatch):
    def no_batches():
        raise AssertionError("a CPU without bf16 units is not probed: no batch may be read")

    auto = T.SpeedOptions(batch_targets=True, auto_bf16=True)
    got, rec = T.resolve_auto(tiny_detector, no_batches, auto, "cpu", flags={"avx2", "avx512f"})
    assert got == T.SpeedOptions(batch_targets=True) and rec["measured"] is False and not rec["chose_bf16"]
    assert "no bf16 units" in rec["reason"]
    # flags that cannot be read (not Linux) say nothing: the probe measures as before
    monkeypatch.setattr(T, "cpu_flags", lambda: None)
    monkeypatch.setattr(T, "benchmark", lambda *a, **k: {"variants": {
        "fp32": {"step_s_median": 1.0, "speedup_vs_baseline": {"median": 1.0, "per_round": [1.0]}},
        "bf16": {"step_s_median": 0.5, "speedup_vs_baseline": {"median": 2.0, "per_round": [2.0]}}}})
    got, rec = T.resolve_auto(tiny_detector, _one_batch, auto, "cpu")
    assert rec["measured"] and rec["chose_bf16"] and got.bf16_stages == ("backbone",)


def test_a_resumed_auto_run_keeps_the_precision_it_started_with(tiny_detector):
    from bench.distributed import DistContext
    from bench.loop.run import _speed_options

    auto = T.SpeedOptions(auto_bf16=True)
    state = {"meta": {"speed": {"bf16_stages": ["backbone"], "channels_last": False, "batch_targets": False}}}

    def no_batches(*a, **k):
        raise AssertionError("a resumed run does not measure again")

    got, rec = _speed_options(auto, state, tiny_detector, no_batches, 1, 0, "cpu", DistContext(device="cpu"))
    assert got == T.SpeedOptions(("backbone",)) and rec["chose_bf16"] and "checkpoint" in rec["reason"]
    plain, rec = _speed_options(T.SpeedOptions(), None, tiny_detector, None, 1, 0, "cpu", DistContext(device="cpu"))
    assert plain == T.SpeedOptions() and rec is None


def test_schema_takes_a_stage_list_or_auto_for_bf16_stages():
    from bench.loop.config import check_overrides
    from tests.test_train_parts import CONFIGS

    assert check_overrides(CONFIGS, "train", ["train.speed.bf16_stages=auto"]) is None
    assert check_overrides(CONFIGS, "train", ["train.speed.bf16_stages=[backbone]"]) is None
    msg = check_overrides(CONFIGS, "train", ["train.speed.bf16_stages=fast"])
    assert "train.speed.bf16_stages=fast: expected a list or one of ['auto']" in msg
