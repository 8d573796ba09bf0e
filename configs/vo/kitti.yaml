# DROID-SLAM publishes no KITTI setting: its demo values are used (DPVO evaluates KITTI with
# input stride 2, DROID with stride 3: choose it with --stride). Forward driving makes the
# translation-only flow the informative part of the frame distance: DROID demo beta 0.3 kept.
# Track refinement when the stream ends (stvo.vo.track_refine, VOConfig.refine): corner tracks
# at the working resolution bundle-adjusted with the VO's keyframe motion as priors. On for
# real video (dis VO, ATE: KITTI 06 0.208 -> 0.155 m, TartanAir P000 0.258 -> 0.115 m, KITTI 07
# unchanged within 2 %; docs/vo_accuracy.md section 5); off in droid.yaml, fast.yaml, demo.yaml.
refine:
  enabled: true
