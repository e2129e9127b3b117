"""Pillar-Bin specifics (Drones 2025, 9, 686) that are not a generic stage.

* :data:`PAPER_PILLAR_CAPS`: the Pillar Feature Net's caps (Sec. 2.1.1): at most
  ``P = 12,000`` pillars per frame, ``n = 100`` points per pillar (zero padding below, random
  sampling above), each point described by the 10 features ``(x, y, z, r, x_c, y_c, z_c,
  x_p, y_p, z_p)`` (PointPillars' 9 plus the pillar-centre ``z`` offset). configs/model/pillarbin.yaml
  sets them; this constant is what its test checks against.
* The size templates (:data:`KITTI_SIZE_TEMPLATES`, :func:`size_templates_from_boxes`) live with
  the bin head that reads them, :mod:`models.heads.size_templates`, and are re-exported here.
"""
from __future__ import annotations

from models.heads.size_templates import KITTI_SIZE_TEMPLATES, size_templates_from_boxes, templates_tensor

__all__ = ["PAPER_PILLAR_CAPS", "KITTI_SIZE_TEMPLATES", "size_templates_from_boxes", "templates_tensor"]

PAPER_PILLAR_CAPS = {"max_pillars": 12000, "max_points_per_pillar": 100, "point_features": 10}
"""Pillar-Bin's Pillar Feature Net caps (paper Sec. 2.1.1)."""
