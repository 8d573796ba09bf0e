# The sparse frontend for any video (stvo.vo.sparse.odometry): Shi-Tomasi corners tracked by KLT at
# the working resolution, PnP per frame, keyframe triangulation and a windowed point BA, a final BA
# over the recent keyframes (values: stvo.vo.config.SparseConfig, with their origin). Several times
# faster than the dense frontend on CPU; it needs texture: on untextured scenes (white walls) use
# the dense frontend (`default`). Measured in docs/experiments.md.
frontend: sparse
