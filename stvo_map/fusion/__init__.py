"""Fusion stage: keyframes -> filtered coloured point cloud and TSDF mesh.

The fusion itself (:mod:`.tsdf`), the map's own pixel budget (:mod:`.map_size`) and the optional
monocular depth prior that fills low-confidence pixels (:mod:`.depth_prior`).
"""
