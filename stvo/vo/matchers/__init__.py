"""Correspondence sources for the VO behind one interface (:class:`~stvo.vo.matchers.base.Matcher`).

* ``dis``: OpenCV DIS optical flow + consistency weights + robust re-weighting; no weights file.
* ``stvo``: the STVO network (:class:`stvo.net.STVONet`), weights by path.
"""
from __future__ import annotations

import torch

from stvo.errors import InputError
from stvo.vo.config import VOConfig
from stvo.vo.matchers.base import Matcher, MatchStep

MATCHERS = ("dis", "stvo")


def build_matcher(name: str, config: VOConfig, device: torch.device | str = "cpu", weights: str | None = None,
                  depth_prior=None) -> Matcher:
    """The matcher ``name`` configured from ``config`` (``weights`` overrides ``config.stvo.weights``;
    ``depth_prior``: the SAM's external depth model, ``stvo`` only)."""
    if depth_prior is not None and name != "stvo":
        raise InputError(f"an external SAM depth (--depth-prior) is for the stvo matcher, not '{name}'")
    if name == "dis":
        from stvo.vo.matchers.dis import DISMatcher

        return DISMatcher(config.dis, device=device)
    if name == "stvo":
        from stvo.vo.matchers.stvo import STVOMatcher

        return STVOMatcher(config.stvo, device=device, weights=weights, depth_prior=depth_prior)
    raise InputError(f"unknown matcher '{name}' (choose from {', '.join(MATCHERS)})")


__all__ = ["MATCHERS", "Matcher", "MatchStep", "build_matcher"]
