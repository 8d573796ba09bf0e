"""Export stage: the map as files.

Mesh, point cloud and camera scene (:mod:`.mesh`), a COLMAP model of the keyframes
(:mod:`.colmap`), a nerfstudio dataset (:mod:`.nerfstudio`).
"""
