# DROID-SLAM demo.py values: its generic setting for unknown videos (with the project's frontend
# changes, see stvo.vo.config.VOConfig.unique_inactive and DISConfig.reuse_tracked_flow;
# droid.yaml turns them off).
# Every VO parameter can be set in a preset file; fields left out keep the defaults of
# stvo.vo.config.VOConfig (documented there, with their origin). Copy a file, edit it and pass
# it with `stvo-map run ... --preset my.yaml`; `--set KEY=VALUE` (e.g. `--set dis.preset=fast`)
# overrides single values on top.
{}
