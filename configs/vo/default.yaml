# DROID-SLAM demo.py values: its generic setting for unknown videos, plus the project's final
# joint BA of the keyframe window (stvo.vo.config.VOConfig.final_ba_updates = 8; droid.yaml
# turns it off). The optional speed changes (VOConfig.unique_inactive,
# DISConfig.reuse_tracked_flow) are off; fast.yaml turns them on.
# Every VO parameter can be set in a preset file; fields left out keep the defaults of
# stvo.vo.config.VOConfig (documented there, with their origin). Copy a file, edit it and pass
# it with `stvo-map run ... --preset my.yaml`; `--set KEY=VALUE` (e.g. `--set dis.preset=fast`)
# overrides single values on top.
# Track refinement when the stream ends (stvo.vo.track_refine, VOConfig.refine): corner tracks
# at the working resolution bundle-adjusted with the VO's keyframe motion as priors. On for
# real video (dis VO, ATE: KITTI 06 0.208 -> 0.155 m, TartanAir P000 0.258 -> 0.115 m, KITTI 07
# unchanged within 2 %; docs/vo_accuracy.md section 5); off in droid.yaml, fast.yaml, demo.yaml.
refine:
  enabled: true
