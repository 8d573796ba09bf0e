# DROID-SLAM evaluation_scripts/test_tum.py.
filter_thresh: 1.75
warmup: 12
keyframe_thresh: 2.25
frontend_thresh: 12.0
frontend_window: 25
beta: 0.6
# The track refinement when the stream ends, on in the presets for real video (why and what it
# measured: stvo.vo.config.TrackRefineConfig, docs/vo.md, docs/experiments.md).
refine:
  enabled: true
