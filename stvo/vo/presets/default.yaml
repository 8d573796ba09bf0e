# DROID-SLAM demo.py values: its generic setting for unknown videos. The project's optional
# frontend changes (stvo.vo.config.VOConfig.unique_inactive, final_ba_updates and
# DISConfig.reuse_tracked_flow) are off; fast.yaml turns the speed ones on.
# Every VO parameter can be set in a preset file; fields left out keep the defaults of
# stvo.vo.config.VOConfig (documented there, with their origin). Copy a file, edit it and pass
# it with `stvo-map run ... --preset my.yaml`; `--set KEY=VALUE` (e.g. `--set dis.preset=fast`)
# overrides single values on top.
{}
