"""The segmentation network behind SeSame's predicted painting: shapes and checks, an overfit of
one simulated frame, the loop training it and writing per-class IoU, painting a dataset with a
checkpoint's predictions (and the cache's checkpoint check), and the 'segment' profile stage."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from bench.data import kitti
from bench.data.dataset import dataset_from_config
from bench.data.painting import (
    MANIFEST,
    PAINTED_FEATURES,
    PaintedCacheMismatch,
    ensure_painted,
    load_segmenter,
    paint_root,
)
from bench.eval.segmentation import confusion_matrix, iou_block
from bench.loop.timing import measure_speed
from bench.synth.generate import generate
from models.build import build_detector, compose_model
from models.segmentation.painted import PaintedDetector

SMALL = ["model.point_cloud_range=[0.0,-12.8,-3.0,25.6,12.8,1.0]"]   # 80 x 80 pillars: fast


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: on a shared 2-core machine two spinning threads per test cost far more."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_seg") / "root"
    generate(out, 4, sensor="hdl64", seed=0, workers=1, val_fraction=0.25, progress=False)
    paint_root(out, ["train", "val"])                       # velodyne_painted_gt: the labels
    return out


def _frame(root: Path, i: int = 0, rng: list[float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Frame i's (N, 4) points in ``rng`` and their (N,) true classes (from the GT painting)."""
    pts = torch.from_numpy(kitti.read_points(root / "training" / "velodyne_painted_gt" / f"{i:06d}.bin", 8).copy())
    r = rng or [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]
    keep = (pts[:, 0] >= r[0]) & (pts[:, 0] < r[3]) & (pts[:, 1] >= r[1]) & (pts[:, 1] < r[4]) \
        & (pts[:, 2] >= r[2]) & (pts[:, 2] < r[5])
    return pts[keep, :4].contiguous(), pts[keep, 4:].argmax(1)


def test_shapes_out_of_range_points_and_construction_errors():
    torch.manual_seed(0)
    net = build_detector(compose_model("seg_pillar_cpu", SMALL))
    a = torch.rand(300, 4) * torch.tensor([25.0, 25.0, 4.0, 1.0]) + torch.tensor([0.0, -12.5, -3.0, 0.0])
    b = torch.cat([a[:50], torch.tensor([[-5.0, 0.0, 0.0, 0.5], [30.0, 0.0, 0.0, 0.5]])])   # 2 out of range
    logits = net([a, b])
    assert logits.shape == (352, 4)
    losses = net.loss([a, b], [torch.randint(0, 4, (300,)), torch.randint(0, 4, (52,))])
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"])
    for name in ("encoder.pfn_layers.0.linear.weight", "point_mlp.0.weight", "classifier.1.weight"):
        assert dict(net.named_parameters())[name].grad.abs().sum() > 0, name
    pred = net.eval().predict([a, b])
    assert [p.shape for p in pred] == [(300,), (52,)] and pred[0].dtype == torch.int64
    assert pred[1][-2:].tolist() == [0, 0]                  # no cell: background
    # eval mode classifies the in-range points alone: the same classes as forward's logits
    far = torch.rand(400, 4) * torch.tensor([60.0, 60.0, 4.0, 1.0]) - torch.tensor([30.0, 30.0, 3.0, 0.0])
    full = net.decode([a, far], *net._logits([a, far]))
    got = net.predict([a, far])
    assert all(torch.equal(g, f) for g, f in zip(got, full))
    assert len(set(got[0].tolist())) > 1 and (got[1] == 0).sum() > 0   # a real mix, not all background
    with pytest.raises(ValueError, match=r"class_weights=\[1.0, 2.0\] has 2 values for 4 classes"):
        build_detector(compose_model("seg_pillar_cpu", SMALL + ["model.segmenter.class_weights=[1.0,2.0]"]))
    with pytest.raises(ValueError, match="encoder.out_channels=32 does not match backbone.in_channels=8"):
        build_detector(compose_model("seg_pillar_cpu", SMALL + ["+model.segmenter.backbone.in_channels=8"]))
    with pytest.raises(ValueError, match="3 point labels for 300 points"):
        net.loss([a], [torch.zeros(3, dtype=torch.long)])


def test_prepare_segmenter_folds_batchnorm_and_keeps_the_classes():
    """The profile's fast path for SeSame's painting: BN folded into the layer before it, the
    BEV maps channels-last; the same logits (to float rounding) and classes; the original intact."""
    from models.inference import prepare_segmenter

    torch.manual_seed(0)
    net = build_detector(compose_model("seg_pillar_cpu", SMALL)).eval()
    for m in net.modules():                  # running statistics away from (0, 1), so folding acts
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    fast = prepare_segmenter(net)
    a = torch.rand(3000, 4) * torch.tensor([25.0, 25.0, 4.0, 1.0]) + torch.tensor([0.0, -12.5, -3.0, 0.0])
    with torch.no_grad():
        bev = fast.bev_features([a])
        want, _ = net.classify([a], net.bev_features([a]), only_inside=True)
        got, _ = fast.classify([a], bev, only_inside=True)
    assert bev.is_contiguous(memory_format=torch.channels_last) and not bev.is_contiguous()
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    agree = float((fast.predict([a])[0] == net.predict([a])[0]).float().mean())
    assert agree > 0.999 and len(set(net.predict([a])[0].tolist())) > 1
    bns = lambda m: sum(isinstance(x, torch.nn.modules.batchnorm._BatchNorm) for x in m.modules())  # noqa: E731
    assert bns(fast) == 0 and bns(net) > 0                                   # the original keeps its BNs


def test_iou_block_from_a_confusion_matrix():
    m = confusion_matrix(torch.tensor([0, 0, 1, 1, 2]), torch.tensor([0, 1, 1, 1, 0]), 4)
    assert m.tolist()[:2] == [[1, 0, 1, 0], [1, 2, 0, 0]]
    block = iou_block(m, ["background", "car", "pedestrian", "cyclist"])
    assert block["iou"]["background"] == pytest.approx(100 / 3) and block["iou"]["car"] == pytest.approx(200 / 3)
    assert block["iou"]["pedestrian"] == 0.0 and block["iou"]["cyclist"] is None     # no true, no predicted point
    assert block["miou"] == pytest.approx((100 / 3 + 200 / 3 + 0) / 3) and block["points"] == 5
    with pytest.raises(ValueError, match="outside 0..3"):
        confusion_matrix(torch.tensor([4]), torch.tensor([0]), 4)


def test_overfits_one_frame_to_a_high_miou(root: Path):
    torch.manual_seed(0)
    pts, labels = _frame(root)
    sub = torch.randperm(len(pts))[:6000]                   # a random 6k of the frame's points: seconds
    pts, labels = pts[sub].contiguous(), labels[sub]
    present = labels.unique().tolist()
    assert len(present) >= 3, f"the subset has classes {present} only"
    net = build_detector(compose_model("seg_pillar_cpu", SMALL))
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    losses = []
    for _ in range(100):
        loss = net.train().loss([pts], [labels])["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:   # running statistics set to this frame's (they lag 100 steps at momentum 0.01)
        m.momentum = 1.0
    with torch.no_grad():
        net.train()(([pts]))
    pred = net.eval().predict([pts])[0]
    block = iou_block(confusion_matrix(pred, labels, 4), net.class_names)
    assert losses[-1] < losses[0] / 5, losses[::10]
    assert block["miou"] > 85.0, block["iou"]


def test_the_loop_trains_it_and_writes_per_class_iou(tmp_path: Path):
    from bench.api import train
    run = train(["model=seg_pillar_cpu", "dataset=synth_tiny_painted_gt", "dataset.generate.num_frames=4",
                 "train=smoke", "train.epochs=1", "train.max_batches_per_epoch=2", "train.batch_size=1",
                 "eval.max_frames=1", "eval.speed.frames=1", "eval.speed.warmup=0", "eval.speed.iterations=1",
                 "log.tensorboard=false", "threads=1", f"data_dir={tmp_path / 'data'}",
                 f"results_dir={tmp_path / 'results'}", *SMALL], run_dir=tmp_path / "run")
    rec = run.record
    assert rec["status"] == "completed", rec.get("error")
    seg = rec["segmentation"]
    assert list(seg["iou"]) == ["background", "car", "pedestrian", "cyclist"] and rec["ap"] is None
    assert all(v is None or 0.0 <= v <= 100.0 for v in seg["iou"].values()) and seg["miou"] is not None
    assert seg["points"] == sum(seg["points_per_class"].values()) > 1000 and rec["val_frames"] == 1
    assert list(rec["speed"]["stages_ms"]) == ["voxelize", "encode", "backbone", "classify"]
    assert len(rec["train"]["loss_history"]) == 1 and rec["train"]["loss_history"][0] > 0
    assert (tmp_path / "run" / rec["artifacts"]["checkpoint"]).is_file()


def test_a_segmentation_model_refuses_data_without_true_point_labels(root: Path):
    plain = OmegaConf.create({"name": "plain", "root": str(root), "generate": None, "num_features": 4,
                              "class_names": ["Car"], "point_cloud_range": [0, -40, -3, 70.4, 40, 1]})
    with pytest.raises(ValueError, match="dataset plain is not painted; use a ground-truth painted dataset"):
        dataset_from_config(plain, "train", point_labels=True)
    pred = OmegaConf.merge(plain, {"name": "pred", "num_features": 8, "velodyne_dir": "velodyne_painted_pred",
                                   "paint": {"segmenter": "seg_pillar_cpu", "checkpoint": "x.pt"}})
    with pytest.raises(ValueError, match=r"pred is painted with predictions \(dataset.paint.checkpoint=x.pt\)"):
        dataset_from_config(pred, "train", point_labels=True)


def _checkpoint(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    net = build_detector(compose_model("seg_pillar_cpu"))
    for m in net.modules():   # varied BN statistics: random weights then predict several classes
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.normal_(0, 0.5)
    torch.save({"model": net.state_dict(), "meta": {"model": "seg_pillar_cpu"}}, path)
    return path


def test_painting_with_a_checkpoints_predictions_and_the_cache_check(root: Path, tmp_path: Path):
    a, b = _checkpoint(tmp_path / "a.pt", 0), _checkpoint(tmp_path / "b.pt", 1)
    cfg = OmegaConf.create({"root": str(root), "velodyne_dir": "velodyne_painted_pred", "num_features": 8,
                            "train_split": "train", "val_split": "val", "generate": None,
                            "paint": {"source_velodyne_dir": "velodyne", "segmenter": "seg_pillar_cpu",
                                      "checkpoint": None}})
    with pytest.raises(ValueError, match="dataset.paint.checkpoint is null"):
        ensure_painted(cfg)
    cfg.paint.checkpoint = str(a)
    ensure_painted(cfg)
    out = root / "training" / "velodyne_painted_pred"
    net = load_segmenter("seg_pillar_cpu", a)
    classes_seen = set()
    for f in sorted(out.glob("*.bin")):
        painted = kitti.read_points(f, PAINTED_FEATURES)
        src = kitti.read_points(root / "training" / "velodyne" / f.name)
        assert painted.shape == (len(src), 8) and np.array_equal(painted[:, :4], src)
        assert np.all(painted[:, 4:].sum(1) == 1)
        with torch.inference_mode():
            want = net.predict([torch.from_numpy(src.copy())])[0].numpy()
        assert np.array_equal(painted[:, 4:].argmax(1), want)
        classes_seen |= set(want.tolist())
    assert len(classes_seen) > 1 and len(list(out.glob("*.bin"))) == 4
    ensure_painted(cfg)                                          # same checkpoint: reused
    cfg.paint.checkpoint = str(b)
    with pytest.raises(PaintedCacheMismatch, match=rf"{MANIFEST}: .*a\.pt.*dataset.paint.checkpoint=.*b\.pt"):
        ensure_painted(cfg)
    with pytest.raises(ValueError, match="trained as model=seg_pillar_cpu, but dataset.paint.segmenter=seg_pillar"):
        load_segmenter("seg_pillar", a)


def test_the_sesame_profile_times_the_segmentation_as_its_first_stage(root: Path):
    torch.manual_seed(0)
    seg = build_detector(compose_model("seg_pillar_cpu", SMALL)).eval()
    det = build_detector(compose_model("sesame_pillar_cpu", SMALL)).eval()
    pipeline = PaintedDetector(seg, det)
    pts, _ = _frame(root)
    speed = measure_speed(pipeline, [pts], "cpu", warmup=0, iterations=1)
    assert list(speed["stages_ms"])[:2] == ["segment", "voxelize"] and speed["stages_ms"]["segment"] > 0
    assert speed["params"] == sum(p.numel() for p in pipeline.parameters())
    painted = pipeline.paint([pts])[0]
    assert painted.shape == (len(pts), 8) and torch.equal(painted[:, 4:].argmax(1), seg.predict([pts])[0])
    a, b = pipeline.predict([pts])[0].detections, det.predict([painted])[0].detections
    assert torch.equal(a.boxes, b.boxes) and torch.equal(a.scores, b.scores)
