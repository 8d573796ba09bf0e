"""Visual odometry: two frontends behind one interface, :class:`~stvo.vo.protocol.Odometry`
(``track(frame)``, ``finish() -> VOResult``).

* ``dense/`` (``frontend: dense``): DROID-VO with a pluggable matcher (``dis`` classical, ``stvo``
  network), :class:`~stvo.vo.dense.odometry.VisualOdometry`.
* ``sparse/`` (``frontend: sparse``): KLT corners, PnP, point BA,
  :class:`~stvo.vo.sparse.odometry.SparseOdometry`.
* shared by both (importing neither): ``result.py`` (:class:`~stvo.vo.result.VOResult`: a pose for
  every frame + the :class:`~stvo.vo.keyframe_set.KeyframeSet`), ``checks.py`` (frame and
  intrinsics checks), ``keyframe_set.py``, ``spill.py`` (bounded-RAM store), ``klt.py`` (corner
  tracks), ``track_refine.py`` (BA over the tracks), ``quality.py`` (tracking quality),
  ``config.py`` (:class:`VOConfig`: it composes ``dense/config.py`` and ``sparse/config.py``; the presets).
* ``protocol.py``: :class:`~stvo.vo.protocol.Odometry`; ``factory.py``:
  :func:`~stvo.vo.factory.make_odometry` builds the frontend a config asks for.
* ``matchers/``: :class:`~stvo.vo.matchers.base.Matcher`, ``dis.py``, ``stvo.py`` (the dense frontend's).
"""
from stvo.vo.config import PRESET_NAMES, VOConfig, preset
from stvo.vo.keyframe_set import KeyframeSet
from stvo.vo.result import VOResult

__all__ = ["PRESET_NAMES", "KeyframeSet", "VOConfig", "VOResult", "preset"]
