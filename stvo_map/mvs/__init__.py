"""Dense multi-view keyframe depth between the VO and fusion (``stvo-map fuse --depth mvs``).

See :mod:`stvo_map.mvs.pipeline` for the steps; :func:`refine_keyframe_depths` is the entry point.
"""
from stvo_map.mvs.config import MVSConfig
from stvo_map.mvs.pipeline import (
    DEPTH_METHODS,
    KeyframeDepths,
    apply_depths,
    ba_keyframe_depths,
    keyframe_depths_for,
    refine_keyframe_depths,
)

__all__ = ["DEPTH_METHODS", "KeyframeDepths", "MVSConfig", "apply_depths", "ba_keyframe_depths",
           "keyframe_depths_for", "refine_keyframe_depths"]
