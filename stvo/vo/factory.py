"""The odometry a config asks for: :func:`make_odometry` builds the dense or the sparse frontend."""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # only the types
    import torch

    from stvo.vo.config import VOConfig
    from stvo.vo.matchers.base import Matcher
    from stvo.vo.protocol import Odometry


def make_odometry(config: VOConfig, matcher: Matcher | None, device: torch.device | str = "cpu",
                  intrinsics=None) -> Odometry:
    """The odometry of ``config.frontend``: :class:`~stvo.vo.dense.odometry.VisualOdometry`
    (``dense``, with ``matcher``) or :class:`~stvo.vo.sparse.odometry.SparseOdometry` (``sparse``:
    its own KLT tracks; ``matcher`` is not used). Both are an :class:`~stvo.vo.protocol.Odometry`
    (``track(frame)``, ``finish(partial)``, ``n_keyframes``)."""
    if config.frontend == "sparse":
        from stvo.vo.sparse.odometry import SparseOdometry

        return SparseOdometry(config, intrinsics=intrinsics)
    if matcher is None:
        raise ValueError("the dense frontend needs a matcher")
    from stvo.vo.dense.odometry import VisualOdometry

    return VisualOdometry(config, matcher, device, intrinsics=intrinsics)
