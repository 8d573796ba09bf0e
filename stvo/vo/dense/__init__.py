"""The dense frontend (``frontend: dense``, DROID-VO): a matcher's 1/8-resolution flow, the keyframe
graph and dense sliding-window BA; the trajectory filler poses the ordinary frames.

* ``odometry.py``: :class:`~stvo.vo.dense.odometry.VisualOdometry`, the stream.
* ``motion_filter.py``, ``graph.py`` (keyframe graph), ``frontend.py`` (init + sliding-window BA),
  ``filler.py`` (non-keyframe poses), ``buffer.py`` (bounded window, archive, pending frames).
"""
