# DROID-SLAM publishes no KITTI setting: its demo values are used (DPVO evaluates KITTI with
# input stride 2, DROID with stride 3: choose it with --stride). Forward driving makes the
# translation-only flow the informative part of the frame distance: DROID demo beta 0.3 kept.
# The track refinement when the stream ends, on in the presets for real video (why and what it
# measured: stvo.vo.config.TrackRefineConfig, docs/vo.md, docs/experiments.md).
refine:
  enabled: true
# Driving footage is textured and moves far between frames: the sparse frontend (KLT corners, PnP,
# point BA at the working resolution) measured more accurate than the dense one on KITTI and 6-9x
# faster (docs/experiments.md). `--frontend dense` (or --set frontend=dense) runs DROID's frontend
# with the values above; the track refinement applies to the dense frontend only.
frontend: sparse
