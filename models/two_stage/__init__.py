"""Two-stage detection parts, reusable by any detector that refines first-stage proposals.

A newcomer's map of PV-RCNN / PV-RCNN++'s second stage (Shi et al. 2020, 2022), in the order
the data flows:

1. :mod:`.proposals` -- the first stage's decoded candidates -> class-agnostic NMS -> the
   top RoIs per frame (512 in training, 100 at test), as padded typed :class:`~.proposals.RoIs`.
2. :mod:`.roi_targets` -- training only: sample 128 RoIs per frame (half foreground) and give
   each its IoU with the best ground truth, its class target and its regression target.
3. The detector pools features onto each RoI's grid points (:func:`.ops.roi_grid_points`);
   that pooling is the detector's business (it knows its features).
4. :mod:`.roi_head` -- the :class:`~.roi_head.RoIHead` contract and :class:`~.roi_head.RoIGridHead`:
   shared FC layers, an IoU-guided confidence and a residual box refinement in each RoI's frame.

:mod:`.ops` holds the point / box operations (points in boxes, farthest point sampling,
ball query, RoI grid points) in plain vectorized torch.
"""
