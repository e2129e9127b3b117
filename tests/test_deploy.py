"""ONNX export (bench.deploy.export, python -m bench.export) and the runtimes of the profile
(bench.deploy.runtimes, python -m bench.profile runtime=...)."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import in_fresh_process

from models.build import build_detector, compose_model

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO / ".." / "shared" / "kitti_samples"
FRAME = KITTI / "training" / "velodyne_reduced" / "000134.bin"
OTHER = KITTI / "testing" / "velodyne_reduced" / "000002.bin"
HAS_ORT = importlib.util.find_spec("onnxruntime") is not None
HAS_OV = importlib.util.find_spec("openvino") is not None
needs_ort = pytest.mark.skipif(not HAS_ORT, reason="onnxruntime not installed (pip install 'lidar-bench[onnx]')")


def _frames() -> tuple[torch.Tensor, torch.Tensor]:
    if not (FRAME.is_file() and OTHER.is_file()):
        pytest.skip(f"real KITTI frames not found under {KITTI} (see ../shared/kitti_samples/README.md)")
    from bench.data.kitti import read_points

    return torch.from_numpy(read_points(FRAME)), torch.from_numpy(read_points(OTHER))


def _model(name: str):
    torch.manual_seed(0)
    det = build_detector(compose_model(name)).eval()
    with torch.no_grad():  # non-trivial BN statistics, so folding them is part of what is compared
        for m in det.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    return det


@needs_ort
@pytest.mark.parametrize("name", ["pointpillars_cpu", "pillarbin_cpu", "second_lite_cpu", "centerpoint_cpu",
                                  "voxelnet_cpu"])
def test_exported_graphs_equal_torch_on_the_real_frame(name: str, tmp_path: Path) -> None:
    pillar = name.startswith(("pointpillars", "pillarbin"))
    if not pillar and importlib.util.find_spec("spconv") is None:
        pytest.skip("spconv not installed")
    from bench.deploy.export import export_detector
    from bench.deploy.runtimes import compare_with_onnxruntime

    frame, other = _frames()
    det = _model(name)
    # Traced on the test-split frame, checked on the val frame: a different pillar count, so
    # the dynamic axis is exercised, not just the traced shapes.
    m = export_detector(det, other, tmp_path / "m.onnx")
    assert set(m["graphs"]) == ({"network", "encoder", "backbone", "head"} if pillar else {"network", "backbone", "head"})
    assert ("encode" in m["torch_stages"]) is (not pillar) and {"voxelize", "postprocess"} <= set(m["torch_stages"])
    assert len(det.voxelizer([frame]).coords) != len(det.voxelizer([other]).coords)
    diffs, ref = compare_with_onnxruntime(det, tmp_path / "m.onnx", frame, return_reference=True)
    assert set(diffs["network"]) == set(m["head"]["exported"])
    # The model's outputs (the head maps, from the one-graph network and from the head graph)
    # within 1e-4 absolute; the intermediate BEV maps of the stage graphs, whose values reach the
    # hundreds here, within 1e-4 of their own scale.
    assert max(max(diffs["network"].values()), max(diffs["head"].values())) < 1e-4, diffs
    for stage in {"encoder", "backbone"} & set(diffs):
        for out_name, d in diffs[stage].items():
            assert d < 1e-4 * max(1.0, float(ref[stage][out_name].abs().max())), (stage, out_name, diffs)


@needs_ort
@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
@in_fresh_process
def test_runtime_predictions_match_torch(runtime: str, tmp_path: Path) -> None:
    if runtime == "openvino" and not HAS_OV:
        pytest.skip("openvino not installed (pip install 'lidar-bench[openvino]')")
    from bench.deploy.export import export_detector
    from bench.deploy.runtimes import build_runner

    frame, _ = _frames()
    det = _model("pillarbin_cpu")
    export_detector(det, frame, tmp_path / "m.onnx")
    runner = build_runner(det, runtime, "fp32", onnx_path=tmp_path / "m.onnx", threads=1)
    with torch.no_grad():
        ref = det([frame])
    got, staged = runner([frame]), runner.head(runner.backbone(runner.encode(runner.voxelize([frame]))))
    for out in (got, staged):
        for f in ref._fields:
            assert torch.allclose(getattr(out, f), getattr(ref, f), atol=1e-4), f
    a, b = runner.predict([frame])[0].candidates, det.predict([frame])[0].candidates
    assert len(a.scores) == len(b.scores) > 0
    assert torch.allclose(a.scores, b.scores, atol=1e-4)


def test_unsupported_runtime_and_precision_name_the_choices() -> None:
    from bench.deploy.runtimes import UnsupportedPrecision, check_choice

    with pytest.raises(ValueError, match="torch, onnxruntime, openvino"):
        check_choice("tensorrt", "fp32")
    with pytest.raises(UnsupportedPrecision, match="supported here are fp32"):
        check_choice("onnxruntime", "bf16")
    with pytest.raises(UnsupportedPrecision, match="fp32, bf16"):
        check_choice("openvino", "int8")


def test_export_rejects_a_wrong_suffix_and_a_missing_manifest(tmp_path: Path) -> None:
    from bench.deploy.export import export_detector, load_manifest

    with pytest.raises(ValueError, match="must end in .onnx"):
        export_detector(_model("pointpillars_cpu"), torch.zeros(1, 4), tmp_path / "m.pt")
    with pytest.raises(FileNotFoundError, match="no export manifest"):
        load_manifest(tmp_path / "none.onnx")


def test_export_command_writes_the_graphs_and_manifest(tmp_path: Path) -> None:
    """``python -m bench.export``'s ``run`` (the command line's body), verify off so that it runs
    without onnxruntime too."""
    from bench.configs import compose
    from bench.export import run

    out = tmp_path / "pp.onnx"
    manifest = run(compose("export", ["model=pointpillars_cpu", f"out={out}", "verify=false", "stages=false"]))
    assert out.exists() and manifest["weights"].startswith("random weights")


@needs_ort
def test_export_command_traces_a_painted_detector_on_a_painted_frame(tmp_path: Path) -> None:
    """SeSame takes x, y, z, r + a 4-class one-hot: the synthetic trace frame is painted with the
    simulator's semantics, and the graphs equal torch on it."""
    from bench.configs import compose
    from bench.export import run

    out = tmp_path / "sesame.onnx"
    manifest = run(compose("export", ["model=sesame_pillar_cpu", f"out={out}", "stages=false"]))
    assert manifest["verify"]["passed"], manifest["verify"]   # before: a 4-feature frame, a shape error


def test_two_stage_export_says_the_second_stage_stays_in_torch_and_runtimes_refuse_it(tmp_path: Path) -> None:
    """PV-RCNN++'s graphs end at its proposal maps: the manifest names the second stage as torch's,
    and a runtime refuses the detector rather than returning first-stage boxes as its detections."""
    from bench.deploy.export import export_detector
    from bench.deploy.runtimes import build_runner

    det = build_detector(compose_model("pv_rcnn_pp_cpu")).eval()
    pts = torch.rand(4000, 4) * torch.tensor([60.0, 60.0, 3.0, 1.0]) + torch.tensor([2.0, -30.0, -2.5, 0.0])
    manifest = export_detector(det, pts, tmp_path / "pv.onnx", stages=False)
    assert "second_stage" in manifest["torch_stages"]
    with pytest.raises(ValueError, match="two-stage detector.*runtime=torch"):
        build_runner(det, "onnxruntime", onnx_path=tmp_path / "pv.onnx")
    single = export_detector(_model("pointpillars_cpu"), pts, tmp_path / "pp.onnx", stages=False)
    assert "second_stage" not in single["torch_stages"]


@needs_ort
def test_profile_cli_times_onnxruntime_on_the_real_frame(tmp_path: Path) -> None:
    _frames()
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "bench.profile", "model=pointpillars_cpu", f"points={FRAME}",
                           "device=cpu", "warmup=1", "iterations=2", "runtime=onnxruntime", "threads=1",
                           f"results_dir={tmp_path / 'results'}"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = tmp_path / "results" / "profile" / "profile_pointpillars_cpu_cpu_fp32__runtime=onnxruntime"
    s = json.loads((run / "profile.json").read_text())["speed"]
    assert s["runtime"] == "onnxruntime" and s["runtime_threads"] == 1 and "voxelize" in s["outside_runtime"]
    assert set(s["stages_ms"]) == {"voxelize", "encode", "backbone", "head", "postprocess"}
    assert s["flops_per_frame"] > 1e9 and s["latency_ms"]["median"] > 0
    assert not (run / "onnx").exists()             # the export was temporary
    bad = subprocess.run([sys.executable, "-m", "bench.profile", "runtime=onnxruntime", "precision=bf16",
                          f"points={FRAME}", f"results_dir={tmp_path / 'r2'}"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300, check=False)
    assert bad.returncode != 0 and "supported here are fp32" in bad.stderr


def test_leaderboard_gains_a_column_per_runtime(tmp_path: Path) -> None:
    import pandas as pd

    from bench.deploy.leaderboard import add_runtime_columns

    def write(name: str, runtime: str | None, median: float, created: str, precision: str = "fp32") -> None:
        speed = {"precision": precision, "latency_ms": {"median": median}, **({"runtime": runtime} if runtime else {})}
        rec = {"model": "pointpillars", "created_at": created, "frames": {"source": "files: x.bin"}, "speed": speed}
        (tmp_path / "profile" / name).mkdir(parents=True)
        (tmp_path / "profile" / name / "profile.json").write_text(json.dumps(rec))

    write("a", None, 300.0, "2026-01-01")              # a record from before the runtime key: torch
    write("b", "openvino", 200.0, "2026-01-01")
    write("c", "openvino", 150.0, "2026-01-02")        # the newer one wins
    write("d", "openvino", 90.0, "2026-01-03", "bf16")  # another precision is not the fp32 column
    table = pd.DataFrame([{"configuration": "pointpillars@kitti"}, {"configuration": "other@kitti"}])
    out = add_runtime_columns(table, ["pointpillars", "other"], tmp_path)
    assert list(out.columns) == ["configuration", "torch_ms", "onnxruntime_ms", "openvino_ms"]
    assert out.iloc[0].tolist()[1:] == ["300.0 (files)", "-", "150.0 (files)"]
    assert out.iloc[1].tolist()[1:] == ["-", "-", "-"]


def test_a_row_painted_by_a_segmenter_takes_the_profile_with_the_segmenter(tmp_path: Path) -> None:
    """SeSame on predicted semantics costs the segmentation too: its row reads the profile that ran
    the segmentation network in front, the ground-truth-painted row the one without."""
    import pandas as pd

    from bench.deploy.leaderboard import add_runtime_columns, row_key

    for name, seg, median in (("plain", None, 150.0), ("seg", {"model": "seg_pillar_cpu"}, 570.0)):
        rec = {"model": "sesame_pillar_cpu", "created_at": "2026-01-01", "segmenter": seg,
               "frames": {"source": "synthetic: x"}, "speed": {"precision": "fp32", "latency_ms": {"median": median}}}
        (tmp_path / "profile" / name).mkdir(parents=True)
        (tmp_path / "profile" / name / "profile.json").write_text(json.dumps(rec))
    table = pd.DataFrame([{"configuration": "gt"}, {"configuration": "pred"}])
    out = add_runtime_columns(table, [row_key("sesame_pillar_cpu", False), row_key("sesame_pillar_cpu", True)], tmp_path)
    assert out["torch_ms"].tolist() == ["150.0 (synthetic)", "570.0 (synthetic)"]


def test_auto_runtime_is_openvino_on_the_cpu_when_installed() -> None:
    from bench.deploy.runtimes import resolve_runtime

    pillar = _model("pillarbin_cpu")
    assert resolve_runtime("auto", "cpu", pillar) == ("openvino" if HAS_OV else "torch")
    assert resolve_runtime("auto", "cuda", pillar) == "torch" and resolve_runtime("onnxruntime", "cpu") == "onnxruntime"
    if importlib.util.find_spec("spconv") is not None:   # spconv detectors: torch was not slower
        assert resolve_runtime("auto", "cpu", _model("second_lite_cpu")) == "torch"


def _openvino_has_bf16() -> bool:
    import openvino

    return "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


@needs_ort
@in_fresh_process
def test_openvino_bf16_keeps_the_stages_outside_bf16_stages_in_fp32(tmp_path: Path) -> None:
    if not HAS_OV:
        pytest.skip("openvino not installed (pip install 'lidar-bench[openvino]')")
    from bench.deploy.export import export_detector
    from bench.deploy.runtimes import UnsupportedPrecision, build_runner

    frame, _ = _frames()
    det = _model("pillarbin_cpu")
    export_detector(det, frame, tmp_path / "m.onnx")
    try:
        runner = build_runner(det, "openvino", "bf16", onnx_path=tmp_path / "m.onnx", threads=1)
    except UnsupportedPrecision as err:
        # OpenVINO compiled the bf16 hint as f32 (AVX2-only CPUs): refused, not an f32 run called
        # bf16. An AVX-512 CPU without BF16 in OPTIMIZATION_CAPABILITIES may still compile bf16
        # (emulated), which the assertions below then check is really bf16.
        assert "has no bf16" in str(err) and not _openvino_has_bf16()
        pytest.skip(f"this CPU compiles OpenVINO's bf16 hint as f32: refused, as checked ({err})")
    assert runner.stage_precision == {"encoder": "fp32", "backbone": "bf16", "head": "fp32"}
    assert not runner.use_network and "network" not in runner.graphs
    with torch.no_grad():
        voxels = det.voxelizer([frame])
        bev = det.encoder(voxels)
        ref = det([frame])
    assert torch.allclose(runner.encode(voxels), bev, atol=1e-4)          # the pillar net stayed fp32
    out = runner([frame])
    diff = max(float((getattr(out, f) - getattr(ref, f)).abs().max()) for f in runner.signature.exported)
    assert 0 < diff < 0.05                                                 # bf16 in the backbone, and only that


@needs_ort
def test_profile_refuses_an_export_of_other_weights(tmp_path: Path) -> None:
    from omegaconf import OmegaConf

    from bench.deploy.export import export_detector
    from bench.deploy.profile import runtime_runner

    frame, _ = _frames()
    other = _model("pointpillars_cpu")
    export_detector(other, frame, tmp_path / "m.onnx")
    torch.manual_seed(1)
    model = build_detector(compose_model("pointpillars_cpu")).eval()
    cfg = OmegaConf.create({"onnx": str(tmp_path / "m.onnx"), "precision": "fp32", "threads": 1,
                            "bf16_stages": ["backbone"], "model": {"name": "pointpillars_cpu"}})
    with pytest.raises(ValueError, match="exported from other weights"):
        runtime_runner(cfg, "onnxruntime", model, frame, tmp_path)
    assert runtime_runner(cfg, "onnxruntime", other, frame, tmp_path).runtime == "onnxruntime"


@needs_ort
def test_onnxruntime_int8_quantises_the_backbone_only(tmp_path: Path) -> None:
    from bench.deploy.export import export_detector
    from bench.deploy.runtimes import build_runner

    frame, other = _frames()
    det = _model("pointpillars_cpu")
    export_detector(det, frame, tmp_path / "m.onnx")
    with pytest.raises(ValueError, match="calibration"):
        build_runner(det, "onnxruntime", "int8", onnx_path=tmp_path / "m.onnx", threads=1)
    runner = build_runner(det, "onnxruntime", "int8", onnx_path=tmp_path / "m.onnx", threads=1, calibration=[other])
    assert runner.stage_precision == {"encoder": "fp32", "backbone": "int8", "head": "fp32"} and not runner.use_network
    with torch.no_grad():
        voxels = det.voxelizer([frame])
        bev = det.encoder(voxels)
        feats = det.backbone(bev)
    assert torch.allclose(runner.encode(voxels), bev, atol=1e-4)          # the pillar net stayed fp32
    q = runner.backbone(bev)
    # Quantised (not equal) and close on average; the largest single error is ~12 % of the map's
    # maximum here (calibrated on another frame), which is why int8 AP is left unclaimed.
    rel = float((q - feats).abs().mean() / feats.abs().mean())
    assert 0 < rel < 0.05, rel
