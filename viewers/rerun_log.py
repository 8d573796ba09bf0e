"""Interactive 3D view without a display server: a Rerun recording (``.rrd``) of a run and its map.

Open the file with the Rerun viewer (``rerun FILE.rrd``, from ``pip install rerun-sdk``). What is
logged (entity paths; timeline ``frame`` = index in the tracked stream):

  world                          view coordinates RDF (OpenCV: x right, y down, z forward), static
  world/camera                   the camera of every frame: pose (``Transform3D``), ``Pinhole``
  world/camera/image             every input frame (JPEG-compressed), ``stvo-map run`` only
  world/trajectory               the whole camera path (``LineStrips3D``), static
  world/keyframe                 pose + ``Pinhole`` of each keyframe, at its frame
  world/keyframe/image           the keyframe's image
  world/keyframe/depth           the keyframe's depth (``DepthImage``, VO units; 0 = no depth)
  world/keyframes                every keyframe's frustum, blue (first) to red (last), static
  world/map/mesh, world/map/points   the fused mesh and point cloud (``stvo-map fuse``), static

rerun-sdk is an optional dependency (``pip install 'stvo-map[viewer]'``); without it
:class:`RerunLog` raises :class:`stvo.errors.InputError` with that one line.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.geom.camera_glyphs import FRUSTUM_EDGES, default_frustum_depth, frustum_mesh, time_colors
from stvo.geom.mesh_types import Mesh, Points

TIMELINE = "frame"
JPEG_QUALITY = 85  # frames are logged JPEG-compressed: ~15x smaller than raw RGB, visually lossless
INSTALL_HINT = "--rerun needs the optional rerun-sdk package: pip install 'stvo-map[viewer]' (or pip install rerun-sdk)"
APP_ID = "stvo-map"


def _import_rerun():
    try:
        import rerun as rr
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    return rr


class RerunLog:
    """A Rerun recording written to ``path`` (call :meth:`close` at the end, or use ``with``).

    Example:
        >>> with RerunLog("run.rrd") as log:
        ...     log.log_frame(0, frame.image, T_wc, intrinsics)
    """

    def __init__(self, path: str | os.PathLike, app_id: str = APP_ID):
        rr = _import_rerun()
        self.rr = rr
        self.path = Path(path)
        if self.path.suffix.lower() != ".rrd":
            raise InputError(f"--rerun: expected a .rrd file name, got {path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(app_id)
        self.rec.save(str(self.path))
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self._closed = False

    # --- helpers -------------------------------------------------------------------------------
    def _time(self, index: int) -> None:
        self.rec.set_time(TIMELINE, sequence=int(index))

    def _pose(self, entity: str, T_wc: np.ndarray, intrinsics: np.ndarray, size_hw: tuple[int, int]) -> None:
        rr = self.rr
        T = np.asarray(T_wc, np.float64)
        fx, fy, cx, cy = np.asarray(intrinsics, np.float64).reshape(4)
        H, W = size_hw
        # Rerun's image coordinates put the image corner at 0 (its default principal point is
        # (W/2, H/2)); OpenCV's put pixel (0, 0)'s centre there: shift by half a pixel
        K = np.array([[fx, 0.0, cx + 0.5], [0.0, fy, cy + 0.5], [0.0, 0.0, 1.0]])
        self.rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                     rr.Pinhole(image_from_camera=K, resolution=[W, H], camera_xyz=rr.ViewCoordinates.RDF))

    def _image(self, entity: str, bgr: np.ndarray, jpeg: bool = True) -> None:
        rr = self.rr
        img = rr.Image(np.ascontiguousarray(np.asarray(bgr, np.uint8)[..., ::-1]))  # RGB
        self.rec.log(entity, img.compress(jpeg_quality=JPEG_QUALITY) if jpeg else img)

    # --- what the commands log -----------------------------------------------------------------
    def log_frame(self, index: int, image_bgr: np.ndarray) -> None:
        """One input frame ``(H, W, 3)`` uint8 BGR at time ``index`` (its pose comes with the trajectory)."""
        self._time(index)
        self._image("world/camera/image", image_bgr)

    def log_trajectory(self, T_wc: np.ndarray, intrinsics: np.ndarray, size_hw: tuple[int, int],
                       frame_index: np.ndarray | None = None) -> None:
        """Every frame's pose ``T_wc (N, 4, 4)`` on the timeline and the path as a static line."""
        rr = self.rr
        T_wc = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)
        idx = np.arange(len(T_wc)) if frame_index is None else np.asarray(frame_index)
        for i, T in zip(idx, T_wc):
            self._time(i)
            self._pose("world/camera", T, intrinsics, size_hw)
        if len(T_wc) >= 2:
            self.rec.log("world/trajectory", rr.LineStrips3D([T_wc[:, :3, 3]], colors=[[80, 80, 80]]), static=True)

    def log_keyframes(self, kfs, frustum_depth: float | None = None) -> None:
        """Keyframe poses, images and depths (a :class:`stvo.vo.keyframe_set.KeyframeSet`) at
        their frames, and all their frustums as a static set of lines."""
        rr = self.rr
        K = len(kfs)
        H, W = kfs.image_size
        for k in range(K):
            self._time(kfs.frame_index[k])
            self._pose("world/keyframe", kfs.T_wc[k], kfs.intrinsics[k], (H, W))
            self._image("world/keyframe/image", kfs.images[k])
            d = kfs.disps_up[k]
            depth = np.where(np.isfinite(d) & (d > 0), 1.0 / np.maximum(d, 1e-12), 0.0).astype(np.float32)
            self.rec.log("world/keyframe/depth", rr.DepthImage(depth, meter=1.0))
        if K:
            depth = frustum_depth or default_frustum_depth(kfs.T_wc[:, :3, 3], float(np.nanmedian(
                1.0 / kfs.disps_up[kfs.disps_up > 0])) if (kfs.disps_up > 0).any() else None)
            strips = [frustum_mesh(kfs.T_wc[k], kfs.intrinsics[k], (H, W), depth)[0][FRUSTUM_EDGES] for k in range(K)]
            segs = np.concatenate(strips)  # (8 K, 2, 3)
            cols = np.repeat(time_colors(K), len(FRUSTUM_EDGES), axis=0)
            self.rec.log("world/keyframes", rr.LineStrips3D(segs, colors=cols), static=True)

    def log_map(self, mesh: Mesh | None = None, points: Points | None = None) -> None:
        """The fused mesh and / or point cloud (world units, vertex colours RGB)."""
        rr = self.rr
        if mesh is not None and not mesh.is_empty:
            self.rec.log("world/map/mesh", rr.Mesh3D(vertex_positions=mesh.vertices.astype(np.float32),
                                                     triangle_indices=mesh.faces.astype(np.uint32),
                                                     vertex_colors=mesh.vertex_colors), static=True)
        if points is not None and len(points):
            self.rec.log("world/map/points", rr.Points3D(points.points.astype(np.float32), colors=points.colors),
                         static=True)

    def close(self) -> None:
        if not self._closed:
            self.rec.flush()
            self.rec.disconnect()
            self._closed = True

    def __enter__(self) -> "RerunLog":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def rerun_for(args) -> tuple[RerunLog | None, bool]:
    """The recording a command logs into: one shared by ``stvo-map all`` (``args.rerun_log``), a new
    one at ``args.rerun``, or none. Returns ``(log, owned)``: the command closes a log it owns."""
    shared = getattr(args, "rerun_log", None)
    if shared is not None:
        return shared, False
    path = getattr(args, "rerun", None)
    if not path:
        return None, False
    return RerunLog(path), True
