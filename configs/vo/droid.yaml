# DROID-SLAM's own frontend behaviour (its demo values, like default.yaml) without the project's
# changes to it: re-added edges are stored again as duplicate inactive edges, and the dis
# matcher's trajectory filler recomputes the flows the motion filter already tracked.
unique_inactive: false
readd_inactive: true
dis:
  reuse_tracked_flow: false
