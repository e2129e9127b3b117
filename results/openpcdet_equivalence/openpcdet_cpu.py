"""Import and build OpenPCDet's PV-RCNN++ (KITTI community config) on a CPU-only machine.

OpenPCDet is not installed or compiled: its Python sources are imported from a checkout
(``OPENPCDET``, the repository root), its compiled CUDA extensions and the packages only its
other datasets and detectors import are replaced by stand-in modules, so that importing
``pcdet.models`` works. Nothing of OpenPCDet is copied here; calling a replaced CUDA op raises,
unless ``cuda_standins.install`` put a CPU version in its place.
"""
from __future__ import annotations

import os
import sys
import types

import numpy as np
import torch

CUDA_EXTENSIONS = ["pcdet.ops.ingroup_inds.ingroup_inds_cuda", "pcdet.ops.roiaware_pool3d.roiaware_pool3d_cuda",
                   "pcdet.ops.pointnet2.pointnet2_stack.pointnet2_stack_cuda",
                   "pcdet.ops.pointnet2.pointnet2_batch.pointnet2_batch_cuda",
                   "pcdet.ops.roipoint_pool3d.roipoint_pool3d_cuda", "pcdet.ops.iou3d_nms.iou3d_nms_cuda",
                   "pcdet.ops.bev_pool.bev_pool_ext"]
# imported at module level by OpenPCDet files PV-RCNN++ does not use (datasets, other detectors)
UNUSED_IMPORTS = ["pcdet.datasets", "pcdet.datasets.augmentor", "SharedArray", "torchvision", "skimage",
                  "skimage.io", "pyquaternion", "av2", "av2.utils", "av2.utils.io", "kornia"]


class _Missing(types.ModuleType):
    """A module whose every attribute is a function that raises when called."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)

        def missing(*args, **kwargs):
            raise RuntimeError(f"{self.__name__}.{name} is not available on this CPU-only build")
        return missing


def _install_stubs() -> None:
    for name in CUDA_EXTENSIONS + UNUSED_IMPORTS:
        sys.modules.setdefault(name, _Missing(name))
        sys.modules[name].__path__ = []          # a package, so dotted imports below it resolve
    numba = types.ModuleType("numba")           # only numba.jit decorators are used at import time
    numba.jit = lambda *a, **k: a[0] if a and callable(a[0]) else (lambda f: f)
    sys.modules.setdefault("numba", numba)
    torch.Tensor.cuda = lambda self, *a, **k: self   # OpenPCDet moves a few buffers with .cuda()


def build_pv_rcnn_plusplus(openpcdet: str):
    """(OpenPCDet's PVRCNNPlusPlus module, its config) built from ``tools/cfgs/kitti_models/
    pv_rcnn_plusplus_reproduced_by_community.yaml`` of the checkout at ``openpcdet``."""
    sys.path.insert(0, openpcdet)
    version = os.path.join(openpcdet, "pcdet", "version.py")
    if not os.path.exists(version):               # written by OpenPCDet's setup.py, which is not run
        raise FileNotFoundError(f"{version} is missing: create it with the line  __version__ = '0.6.0'")
    _install_stubs()
    from pcdet.config import cfg, cfg_from_yaml_file
    from pcdet.models.detectors.pv_rcnn_plusplus import PVRCNNPlusPlus
    cwd = os.getcwd()
    os.chdir(os.path.join(openpcdet, "tools"))    # the config names its base config relative to tools/
    try:
        cfg_from_yaml_file("cfgs/kitti_models/pv_rcnn_plusplus_reproduced_by_community.yaml", cfg)
    finally:
        os.chdir(cwd)
    dc = cfg.DATA_CONFIG
    pcr = np.array(dc.POINT_CLOUD_RANGE, dtype=np.float32)
    vox = next(p for p in dc.DATA_PROCESSOR if p.NAME == "transform_points_to_voxels")
    vs = np.array(vox.VOXEL_SIZE, dtype=np.float32)
    dataset = types.SimpleNamespace(class_names=cfg.CLASS_NAMES, point_cloud_range=pcr, voxel_size=vs,
                                    grid_size=np.round((pcr[3:] - pcr[:3]) / vs).astype(np.int64),
                                    depth_downsample_factor=None,
                                    point_feature_encoder=types.SimpleNamespace(num_point_features=4))
    return PVRCNNPlusPlus(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset), cfg
