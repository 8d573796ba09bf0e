# DROID-SLAM evaluation_scripts/test_tum.py.
filter_thresh: 1.75
warmup: 12
keyframe_thresh: 2.25
frontend_thresh: 12.0
frontend_window: 25
beta: 0.6
# Track refinement when the stream ends (stvo.vo.track_refine, VOConfig.refine): corner tracks
# at the working resolution bundle-adjusted with the VO's keyframe motion as priors. On for
# real video (dis VO, ATE: KITTI 06 0.208 -> 0.155 m, TartanAir P000 0.258 -> 0.115 m, KITTI 07
# unchanged within 2 %; docs/vo_accuracy.md section 5); off in droid.yaml, fast.yaml, demo.yaml.
refine:
  enabled: true
