"""The leader-follower pose study.

Modules: :mod:`paths` (drive paths and kinematics), :mod:`ego` (the follower's IMU/GNSS ego
pose), :mod:`world` and :mod:`sequences` (simulated sequences and the KITTI training set, on the
simulator's API), :mod:`extract` (leader pose from detections), :mod:`filter` (CTRV/CV filter),
:mod:`controller`, :mod:`metrics`, :mod:`run` (one detector over one sequence), :mod:`tables`
and :mod:`plots`. The command is ``python -m bench.pose_study``.
"""
