"""Visual odometry: DROID-VO frontend with a pluggable matcher (``dis`` classical, ``stvo`` network).

* :class:`~stvo.vo.odometry.VisualOdometry` (``odometry.py``): ``track(timestamp, image)`` per
  frame, ``terminate()`` -> :class:`~stvo.vo.odometry.VOResult` (a pose for every frame + the
  :class:`~stvo.vo.keyframe_set.KeyframeSet`).
* ``config.py``: :class:`VOConfig` and the presets (DROID-SLAM's published values).
* ``motion_filter.py``, ``graph.py`` (keyframe graph), ``frontend.py`` (init + sliding-window BA),
  ``filler.py`` (non-keyframe poses), ``buffer.py`` (bounded window, archive and disk spill).
* ``matchers/``: :class:`~stvo.vo.matchers.base.Matcher`, ``dis.py``, ``stvo.py``.
* ``sparse_odometry.py`` / ``sparse_map.py``: the sparse frontend (``frontend: sparse``: KLT corners,
  PnP, point BA), with the same interface; :func:`~stvo.vo.odometry.make_odometry` picks by config.
"""
from stvo.vo.config import PRESET_NAMES, VOConfig, preset
from stvo.vo.keyframe_set import KeyframeSet

__all__ = ["PRESET_NAMES", "KeyframeSet", "VOConfig", "VOResult", "VisualOdometry", "preset"]


def __getattr__(name):  # lazy: importing stvo.vo must not import OpenCV / the network
    if name in ("VisualOdometry", "VOResult"):
        from stvo.vo import odometry

        return getattr(odometry, name)
    raise AttributeError(name)
