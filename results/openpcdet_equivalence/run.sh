#!/bin/sh
# PV-RCNN++: the harness against OpenPCDet's own modules on KITTI frame 000134 (README.md here).
# Needs an OpenPCDet checkout (any path; nothing is built or installed from it), a file
# pcdet/version.py in it (OpenPCDet's setup.py writes it; here: echo "__version__ = '0.6.0'"),
# and easydict (pip install easydict), which OpenPCDet's config reader imports.
# From the repository root, in the project's virtual environment:
set -e
: "${OPENPCDET:?set OPENPCDET to an OpenPCDet checkout}"
R=results/openpcdet_equivalence
export OMP_NUM_THREADS=1        # as the committed run (one thread; it ran beside two trainings)
python $R/compare_pv_rcnn_pp.py --openpcdet "$OPENPCDET" --neighbor-order first --out $R/pv_rcnn_pp_000134.json
# The configs' default (keeps the nearest 1000 of a crowded cube), for comparison (README.md):
python $R/compare_pv_rcnn_pp.py --openpcdet "$OPENPCDET" --neighbor-order nearest --out $R/pv_rcnn_pp_000134_nearest.json
