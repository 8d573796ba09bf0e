"""The sparse frontend (``frontend: sparse``): KLT corner tracks, PnP, point BA at the working
resolution (docs/vo_sparse.md).

* ``odometry.py``: :class:`~stvo.vo.sparse.odometry.SparseOdometry`, the stream.
* ``point_map.py`` (points, triangulation, BA, keyframe depth), ``reobserve.py`` (search by projection).
"""
