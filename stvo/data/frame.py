"""The reader interface: :class:`Frame` and :class:`FrameSource`.

A :class:`FrameSource` is an iterable of :class:`Frame` s of one camera: frame selection (``start``,
``end``, ``stride``), preprocessing (:mod:`stvo.data.preprocess`) and ground truth association are
done here once for all formats; each reader only says how many raw frames there are, their
timestamps, how to load raw image ``i`` (and depth ``i``), and the camera.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from stvo.data.preprocess import PreprocessConfig, Preprocessor
from stvo.errors import InputError


@dataclass
class Frame:
    """One preprocessed frame.

    Attributes:
        timestamp: seconds (dataset time, or frame index / fps for videos and image folders).
        image: ``(H, W, 3)`` uint8 BGR.
        intrinsics: ``(4,)`` float64 ``fx fy cx cy`` at this image's resolution.
        T_wc: ``(4, 4)`` float64 ground-truth camera-to-world pose (OpenCV camera axes) or ``None``.
        depth: ``(H, W)`` float32 metric ground-truth depth (0 = invalid) or ``None``.
        index: position of the frame in the source (0 .. len - 1).
        source_index: the frame's number in the raw input (before start / stride).
    """

    timestamp: float
    image: np.ndarray
    intrinsics: np.ndarray
    T_wc: np.ndarray | None = None
    depth: np.ndarray | None = None
    index: int = 0
    source_index: int = 0


class FrameSource(ABC):
    """Base class of every reader.

    Subclasses call :meth:`_setup` from their ``__init__`` and implement :meth:`_load_image`
    (and :meth:`_load_depth` when they have depth).

    Attributes:
        name: format name (``"video"``, ``"images"``, ``"tum"``, ``"euroc"``, ``"kitti"``,
            ``"eth3d"``, ``"tartanair"``).
        path: the input path.
        native_size: ``(W, H)`` of the raw images.
        native_intrinsics: ``(4,)`` raw camera intrinsics.
        distortion: ``(k,)`` radtan coefficients (``(0,)`` when none).
        intrinsics: ``(4,)`` intrinsics of the frames this source yields (after preprocessing).
        image_size: ``(W, H)`` of the frames this source yields.
        has_ground_truth: at least one selected frame has a ground-truth pose.
        has_depth: the frames carry ground-truth depth.
        intrinsics_source: where the camera came from: ``dataset`` (the format's own calibration),
            or, for videos and image folders, ``--intrinsics``, ``calib file``, ``exif``, ``guess``.
        intrinsics_note: one line saying so (``None`` for datasets).
        exif_focal_px: the EXIF focal length of the upright images in pixels, or ``None``.
    """

    name: str = "?"
    intrinsics_source: str = "dataset"
    intrinsics_note: str | None = None
    exif_focal_px: float | None = None
    # preprocessed images kept by hold_images / handed over by reuse_images: frame index -> (H, W, 3)
    _held: dict | None = None
    _holds: bool = False  # this source fills _held (else it takes from it)

    def _setup(
        self,
        path: str | Path,
        *,
        native_size: tuple[int, int],
        native_intrinsics: np.ndarray,
        distortion: np.ndarray | None,
        raw_timestamps: np.ndarray,
        raw_T_wc: np.ndarray | None = None,
        has_depth: bool = False,
        start: int = 0,
        end: int | None = None,
        stride: int = 1,
        preprocess: PreprocessConfig | None = None,
    ) -> None:
        self.path = Path(path)
        self.native_size = (int(native_size[0]), int(native_size[1]))
        self.native_intrinsics = np.asarray(native_intrinsics, dtype=np.float64).reshape(4)
        self.distortion = np.zeros(0) if distortion is None else np.asarray(distortion, np.float64).reshape(-1)
        self._pre = Preprocessor(self.native_size, self.native_intrinsics, self.distortion, preprocess)
        self.raw_timestamps = np.asarray(raw_timestamps, dtype=np.float64).reshape(-1)
        n = len(self.raw_timestamps)
        if stride < 1:
            raise InputError(f"stride must be >= 1, got {stride}")
        if start < 0:
            raise InputError(f"start must be >= 0, got {start}")
        stop = n if end is None else min(int(end), n)
        self._indices = np.arange(int(start), stop, int(stride), dtype=np.int64)
        if len(self._indices) == 0:
            raise InputError(f"{self.path}: no frames selected ({n} frames, start={start}, end={end}, stride={stride})")
        if raw_T_wc is not None:
            raw_T_wc = np.asarray(raw_T_wc, dtype=np.float64)
            if raw_T_wc.shape != (n, 4, 4):
                raise ValueError(f"raw_T_wc must be ({n}, 4, 4), got {raw_T_wc.shape}")
        self._raw_T_wc = raw_T_wc
        self.has_depth = bool(has_depth)

    # -- what subclasses provide -----------------------------------------------------------
    @abstractmethod
    def _load_image(self, raw_index: int) -> np.ndarray:
        """Raw image ``raw_index`` as read from disk (any channel count, uint8)."""

    def _load_depth(self, raw_index: int) -> np.ndarray | None:
        """Raw metric depth ``(H0, W0)`` of frame ``raw_index`` (or ``None``)."""
        return None

    # -- public interface -------------------------------------------------------------------
    @property
    def intrinsics(self) -> np.ndarray:
        return self._pre.intrinsics.copy()

    @property
    def image_size(self) -> tuple[int, int]:
        return self._pre.out_size

    @property
    def resize_scale(self) -> tuple[float, float]:
        """``(sx, sy)``: working size over native size (before the crop; intrinsics scale by it)."""
        return self._pre.scale

    @property
    def undistorts(self) -> bool:
        """Whether frames are undistorted."""
        return self._pre.undistorts

    @property
    def timestamps(self) -> np.ndarray:
        """``(N,)`` timestamps of the selected frames."""
        return self.raw_timestamps[self._indices].copy()

    @property
    def source_indices(self) -> np.ndarray:
        """``(N,)`` raw frame numbers of the selected frames."""
        return self._indices.copy()

    def _gt_selected(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._raw_T_wc is None:
            return None
        T = self._raw_T_wc[self._indices]
        ok = np.isfinite(T).all(axis=(1, 2))
        if not ok.any():
            return None
        return self.timestamps[ok], T[ok].copy()

    @property
    def has_ground_truth(self) -> bool:
        return self._gt_selected() is not None

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Ground truth of the selected frames that have it.

        Returns:
            ``timestamps (M,)`` and ``T_wc (M, 4, 4)`` (OpenCV camera axes), or ``None``.
        """
        return self._gt_selected()

    def __len__(self) -> int:
        return len(self._indices)

    # -- another order of the selected frames (image folders: ``run --order retrieval``) ----------
    _stream_times: np.ndarray | None = None  # (N,) timestamps the frames carry after reorder(), else None

    def reorder(self, order) -> None:
        """Yield the selected frames in ``order``: ``(N,)`` a permutation of ``0 .. len - 1`` (positions
        in the current selection). Frame ``i`` is then the frame that was at ``order[i]``; its
        ``timestamp`` is the ``i``-th smallest of the selection's timestamps (the odometry needs them
        increasing, and interpolates poses in time), while :attr:`timestamps`, :attr:`source_indices`
        and the ground truth keep each frame's own time (:attr:`stream_timestamps`: the frames' times)."""
        order = np.asarray(order, np.int64).reshape(-1)
        if not np.array_equal(np.sort(order), np.arange(len(self))):
            raise ValueError(f"reorder: not a permutation of 0..{len(self) - 1}")
        own = self.raw_timestamps[self._indices]
        self._indices = self._indices[order]
        self._stream_times = np.sort(own)
        self._held = {} if self._holds else None  # held images are keyed by the old positions

    @property
    def stream_timestamps(self) -> np.ndarray:
        """``(N,)`` the timestamps the frames carry (:attr:`timestamps` unless :meth:`reorder` ran)."""
        return self.timestamps if self._stream_times is None else self._stream_times.copy()

    def _make_frame(self, i: int, raw: int, raw_image: np.ndarray | None, image: np.ndarray | None = None) -> Frame:
        """The frame of raw image ``raw_image``, or of the already preprocessed ``image``."""
        T = None
        if self._raw_T_wc is not None and np.isfinite(self._raw_T_wc[raw]).all():
            T = self._raw_T_wc[raw].copy()
        depth = None
        if self.has_depth:
            d = self._load_depth(raw)
            depth = None if d is None else self._pre.depth(d)
        return Frame(
            timestamp=float(self.raw_timestamps[raw] if self._stream_times is None else self._stream_times[i]),
            image=self._pre.image(raw_image) if image is None else image,
            intrinsics=self.intrinsics,
            T_wc=T,
            depth=depth,
            index=int(i),
            source_index=int(raw),
        )

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range ({n} frames)")
        i %= n
        raw = int(self._indices[i])
        return self._frame(i, raw, lambda: self._load_image(raw))

    def _frame(self, i: int, raw: int, load) -> Frame:
        """Frame ``i`` (raw number ``raw``): its image handed over (:meth:`reuse_images`) or
        ``load()``-ed and preprocessed; kept when this source holds its images."""
        if self._held is not None and not self._holds and i in self._held:  # decoded before
            frame = self._make_frame(i, raw, None, image=self._held.pop(i))
        else:
            frame = self._make_frame(i, raw, load())
        if self._holds:
            self._held[i] = frame.image
        return frame

    # -- one decoding for two readers of the same frames ------------------------------------------
    def hold_images(self) -> None:
        """Keep the preprocessed image of every frame read from now on, for another source of the
        same frames to take (:meth:`reuse_images`) instead of decoding it again (self-calibration
        reads the first frames of an input before the VO reads them all: ``(H, W, 3)`` uint8 each,
        584x328: 0.57 MB)."""
        self._held, self._holds = {}, True

    def release_images(self) -> None:
        """Stop holding images (:meth:`hold_images`) and drop those held."""
        self._held, self._holds = None, False

    def _pixels_key(self) -> tuple:
        return (type(self).__name__, str(self.path), tuple(self._indices.tolist()), self.native_size,
                self._pre.out_size, self._pre.config.crop_multiple)

    def reuse_images(self, other: "FrameSource") -> int:
        """Take the images ``other`` held (:meth:`hold_images`) when they are this source's own
        pixels: the same input, frames and sizes, and neither source undistorts (the camera then
        changes only the intrinsics, not the pixels). Each taken image is handed over once (its
        memory goes when the frame has been read). Returns the number of images taken."""
        if not other._holds or other._held is None:
            return 0
        if self._pre.undistorts or other._pre.undistorts or self._pixels_key() != other._pixels_key():
            return 0
        self._held, self._holds = other._held, False
        other._held, other._holds = None, False
        return len(self._held)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        w, h = self.image_size
        return f"<{type(self).__name__} {self.name} {self.path} {len(self)} frames {w}x{h}>"
