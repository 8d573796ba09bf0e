# DROID-SLAM's own frontend behaviour spelled out (the defaults except the final joint BA, which
# DROID-VO does not run: final_ba_updates 0): re-added edges are stored again as duplicate
# inactive edges, and the dis matcher's trajectory filler computes the flows the motion filter
# already tracked again. Compare with fast.yaml.
unique_inactive: false
readd_inactive: true
final_ba_updates: 0
dis:
  reuse_tracked_flow: false
stvo:
  motion: network           # DROID's motion filter: one network update from the identity
