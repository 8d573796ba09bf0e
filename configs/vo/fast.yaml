# DROID demo values plus the project's optional speed changes: one inactive edge per (i, j)
# instead of a copy per re-add (VOConfig.unique_inactive), and the trajectory filler reuses the
# motion filter's tracked flows (DISConfig.reuse_tracked_flow). Measured CPU speed-up over
# droid.yaml: 1.11x on KITTI 06 (0-50), 1.02x on a 300-frame synthetic video (docs/experiments.md);
# not the default because its accuracy effect on KITTI 07 could not be separated yet.
unique_inactive: true
dis:
  reuse_tracked_flow: true
