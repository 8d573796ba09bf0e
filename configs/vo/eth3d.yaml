# DROID-SLAM evaluation_scripts/test_eth3d.py.
filter_thresh: 2.0
warmup: 8
keyframe_thresh: 3.5
frontend_thresh: 16.0
frontend_window: 16
beta: 0.5
# The track refinement when the stream ends, on in the presets for real video (why and what it
# measured: stvo.vo.config.TrackRefineConfig, docs/vo.md, docs/experiments.md).
refine:
  enabled: true
