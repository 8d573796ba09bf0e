# A suite of stvo-map bench (stvo_map/bench/suite.py): short clips of four benchmarks in their own
# layouts under one folder, run as one command (one table per benchmark in OUT/<name>/, all in
# OUT/suite.md):
#
#   stvo-map bench --suite configs/bench/clips.yaml --root DATA --runs 3 --out OUT [--ray --jobs 2]
#
# DATA/kitti/sequences/06, 07 + DATA/kitti/poses/06.txt, 07.txt   (KITTI odometry)
# DATA/tartanair/<...>/image_left/                               (every TartanAir trajectory found)
# DATA/7scenes/seq_0000_0399/rgb.txt ...                          (7-Scenes in the TUM RGB-D layout)
#
# Roots are relative to --root (or, without it, to this file's folder).
benchmarks:
  kitti:
    dataset: kitti
    root: kitti
    sequences: ["06", "07"]
  tartanair:
    dataset: tartanair
    root: tartanair
  7scenes:
    dataset: tum
    root: 7scenes
    sequences: [seq_0000_0399]
