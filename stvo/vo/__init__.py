"""Visual odometry: two frontends with one interface (``track(frame)``, ``terminate()``).

* ``dense/`` (``frontend: dense``): DROID-VO with a pluggable matcher (``dis`` classical, ``stvo``
  network), :class:`~stvo.vo.dense.odometry.VisualOdometry`.
* ``sparse/`` (``frontend: sparse``): KLT corners, PnP, point BA,
  :class:`~stvo.vo.sparse.odometry.SparseOdometry`.
* shared by both (importing neither): ``result.py`` (:class:`~stvo.vo.result.VOResult`: a pose for
  every frame + the :class:`~stvo.vo.keyframe_set.KeyframeSet`), ``checks.py`` (frame and
  intrinsics checks), ``keyframe_set.py``, ``spill.py`` (bounded-RAM store), ``klt.py`` (corner
  tracks), ``track_refine.py`` (BA over the tracks), ``quality.py`` (tracking quality),
  ``config.py`` (:class:`VOConfig` and the presets).
* ``factory.py``: :func:`~stvo.vo.factory.make_odometry` builds the frontend a config asks for.
* ``matchers/``: :class:`~stvo.vo.matchers.base.Matcher`, ``dis.py``, ``stvo.py`` (the dense frontend's).
"""
from stvo.vo.config import PRESET_NAMES, VOConfig, preset
from stvo.vo.keyframe_set import KeyframeSet

__all__ = ["PRESET_NAMES", "KeyframeSet", "VOConfig", "VOResult", "VisualOdometry", "preset"]


def __getattr__(name):  # lazy: importing stvo.vo must not import OpenCV / the network
    if name == "VisualOdometry":
        from stvo.vo.dense.odometry import VisualOdometry

        return VisualOdometry
    if name == "VOResult":
        from stvo.vo.result import VOResult

        return VOResult
    raise AttributeError(name)
