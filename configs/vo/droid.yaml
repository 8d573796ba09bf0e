# DROID-SLAM's own frontend behaviour (its demo values, like default.yaml) without the project's
# changes to it: re-added edges are stored again as duplicate inactive edges.
unique_inactive: false
readd_inactive: true
