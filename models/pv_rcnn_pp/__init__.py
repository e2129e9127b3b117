"""PV-RCNN++ (``model=pv_rcnn_pp`` / ``pv_rcnn_pp_cpu``): :class:`~models.pv_rcnn_pp.detector.PVRCNNPlusPlus`,
its keypoint stage (:mod:`.keypoints`), VectorPool (:mod:`.vector_pool`), RoI-grid pooling
(:mod:`.roi_grid`) and the OpenPCDet key mapping (:mod:`.openpcdet`)."""
