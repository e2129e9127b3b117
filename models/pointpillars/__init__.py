"""KITTI PointPillars and loading OpenPCDet's PointPillars checkpoints.

``load_openpcdet(ckpt)`` builds ``configs/model/pointpillars.yaml`` (the configuration of OpenPCDet's
``tools/cfgs/kitti_models/pointpillar.yaml``) and loads an OpenPCDet checkpoint into it, so
published weights can be evaluated and profiled here; ``openpcdet_head_maps`` returns the raw
head maps in OpenPCDet's layout for comparison with OpenPCDet itself.
"""
from models.pointpillars.openpcdet import (
                                           OPENPCDET_IGNORED_KEYS,
                                           CheckpointMismatchError,
                                           load_openpcdet,
                                           map_openpcdet_state_dict,
                                           openpcdet_head_maps,
)

__all__ = ["OPENPCDET_IGNORED_KEYS", "CheckpointMismatchError", "load_openpcdet", "map_openpcdet_state_dict",
           "openpcdet_head_maps"]
