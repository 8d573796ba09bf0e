"""COLMAP structure-from-motion through pycolmap, one driver (:mod:`.driver`: cameras, pycolmap's
incremental pipeline options, mapping, the largest model) for:

* :mod:`.sfm`: SIFT, sequential matching and incremental mapping on frames with a known, fixed
  camera (the peer of ``colmap-check``, ``bench_vo --vs-colmap`` and ``bench_captures``);
* :mod:`.track_sfm`: incremental mapping on given feature tracks, refining the camera (for
  self-calibration);
* :mod:`.check`: a VO trajectory against COLMAP's (``stvo-map colmap-check``).
"""
