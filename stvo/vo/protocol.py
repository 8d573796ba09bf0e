"""The interface of every odometry: :class:`Odometry` (the dense and the sparse frontend have it).

A caller builds one with :func:`stvo.vo.factory.make_odometry`, feeds it the frames in order and
asks for the result once the stream ends:

    >>> vo = make_odometry(cfg, matcher, device, intrinsics=K)
    >>> for frame in frames:
    ...     vo.track(frame)
    >>> res = vo.finish()             # VOResult: a pose for every frame + the keyframe set
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:  # only the types
    from stvo.data.frame import Frame
    from stvo.vo.result import VOResult


@runtime_checkable
class Odometry(Protocol):
    """Frames in, a pose for every frame and the keyframes out.

    Implemented by :class:`~stvo.vo.dense.odometry.VisualOdometry` and
    :class:`~stvo.vo.sparse.odometry.SparseOdometry`.
    """

    def track(self, frame: Frame, lost: bool = False) -> bool:
        """Process the next frame (a :class:`~stvo.data.frame.Frame`: ``timestamp``, ``image`` (H, W, 3)
        uint8 BGR, ``intrinsics`` (4,) or None, ``source_index``); True when it became a keyframe.
        ``lost``: the tracking-quality monitor calls it lost (:mod:`stvo.vo.quality`): a frontend that
        relocalizes online (:mod:`stvo.vo.reloc`) looks it up among its earlier keyframes; the ids it
        relocalized are its ``relocalizations`` (run.json ``online_relocalizations``).
        Raises :class:`~stvo.errors.InputError` on a bad frame (size, type, timestamp)."""
        ...

    def finish(self, partial: bool = False) -> VOResult:
        """End of the stream: the poses of every frame and the keyframe set (idempotent; ``track``
        may not be called after it). ``partial``: the stream was cut short (recorded in the result)."""
        ...

    @property
    def n_keyframes(self) -> int:
        """Keyframes so far."""
        ...
