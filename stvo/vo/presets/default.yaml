# DROID-SLAM demo.py values: its generic setting for unknown videos, plus the project's final
# joint BA of the keyframe window (stvo.vo.config.VOConfig.final_ba_updates = 8; droid.yaml
# turns it off). The optional speed changes (VOConfig.unique_inactive,
# DISConfig.reuse_tracked_flow) are off; fast.yaml turns them on.
# Every VO parameter can be set in a preset file; fields left out keep the defaults of
# stvo.vo.config.VOConfig (documented there, with their origin). Copy a file, edit it and pass
# it with `stvo-map run ... --preset my.yaml`; `--set KEY=VALUE` (e.g. `--set dis.preset=fast`)
# overrides single values on top.
# The track refinement when the stream ends, on in the presets for real video (why and what it
# measured: stvo.vo.config.TrackRefineConfig, docs/vo.md, docs/experiments.md).
refine:
  enabled: true
