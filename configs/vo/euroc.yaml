# DROID-SLAM evaluation_scripts/test_euroc.py.
filter_thresh: 2.4
warmup: 15
keyframe_thresh: 3.5
frontend_thresh: 17.5
frontend_window: 20
beta: 0.3
# Track refinement when the stream ends (stvo.vo.track_refine, VOConfig.refine): corner tracks
# at the working resolution bundle-adjusted with the VO's keyframe motion as priors. On for
# real video (dis VO, ATE: KITTI 06 0.208 -> 0.155 m, TartanAir P000 0.258 -> 0.115 m, KITTI 07
# unchanged within 2 %; docs/vo_accuracy.md section 5); off in droid.yaml, fast.yaml, demo.yaml.
refine:
  enabled: true
