"""Both frontends have the :class:`~stvo.vo.protocol.Odometry` interface, built by the factory."""
from __future__ import annotations

import inspect

import numpy as np
import pytest

from stvo.vo.config import preset
from stvo.vo.dense.odometry import VisualOdometry
from stvo.vo.factory import make_odometry
from stvo.vo.matchers.dis import DISMatcher
from stvo.vo.protocol import Odometry
from stvo.vo.sparse.odometry import SparseOdometry

K = np.array([200.0, 200.0, 159.5, 119.5])


@pytest.mark.parametrize("name, cls", [("default", VisualOdometry), ("sparse", SparseOdometry)])
def test_each_frontend_is_an_odometry(name, cls):
    cfg = preset(name)
    vo = make_odometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=K)
    assert type(vo) is cls and isinstance(vo, Odometry)
    for method in ("track", "finish"):  # same parameters as the protocol, in the same order
        want = list(inspect.signature(getattr(Odometry, method)).parameters)
        assert list(inspect.signature(getattr(cls, method)).parameters) == want
    assert vo.n_keyframes == 0


def test_an_object_without_finish_is_not_an_odometry():
    class TrackOnly:
        n_keyframes = 0

        def track(self, frame):
            return False

    assert not isinstance(TrackOnly(), Odometry)
