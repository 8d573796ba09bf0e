# DROID-SLAM evaluation_scripts/test_euroc.py.
filter_thresh: 2.4
warmup: 15
keyframe_thresh: 3.5
frontend_thresh: 17.5
frontend_window: 20
beta: 0.3
# The track refinement when the stream ends, on in the presets for real video (why and what it
# measured: stvo.vo.config.TrackRefineConfig, docs/vo.md, docs/experiments.md).
refine:
  enabled: true
