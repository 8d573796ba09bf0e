"""The compiled part of the package (everything else is in pyproject.toml): the point BA's inner
loops (stvo/geom/_point_ba_c.c, wrapped by stvo.geom.point_ba_kernels) and the correlation
lookup of the ``stvo`` matcher (stvo/net/_corr_c.c, called by stvo.net.corr.window_lookup).
``-ffp-contract=off``: no fused multiply-adds, so every machine computes the same IEEE results."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("stvo.geom._point_ba_c", ["stvo/geom/_point_ba_c.c"],
                             extra_compile_args=["-O2", "-ffp-contract=off"]),
                   Extension("stvo.net._corr_c", ["stvo/net/_corr_c.c"],
                             extra_compile_args=["-O3", "-ffp-contract=off"])])
