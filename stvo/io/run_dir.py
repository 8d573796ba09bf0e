"""The run folder: every file name that ``stvo-map run / fuse / colmap-check / render`` write, and their readers.

One place owns the layout, so that the commands (writers), the viewers and the benchmarks
(readers) cannot disagree on a name::

    RUN_DIR/
      trajectory_tum.txt         run: a camera-to-world pose of every frame (TUM)
      keyframes.npz              run: keyframe poses, depths, images, intrinsics
      trajectory_vo_tum.txt      run (odometry stage): the VO's own poses, before the global optimization
      keyframes_vo.npz           run (odometry stage): the VO's own keyframes, before it (the same file as
                                 keyframes.npz, a hard link, when the global optimization left them as they were)
      run.json                   run: inputs, settings, timings, warnings (written last)
      ate.json                   run, with ground truth: Sim(3) ATE
      calib_estimated.txt        run --calib auto: the self-calibrated camera
      error.log                  any command, after an unexpected error: its traceback
      colmap_check.json          colmap-check: report (written last)
      colmap_trajectory_tum.txt  colmap-check: COLMAP's trajectory
      colmap_sfm/                colmap-check: COLMAP's model
      report.html                render: the report page
      map/                       fuse (MapDir): mesh.{ply,glb,obj}, points.ply, cameras.glb, map.json,
                                 depths.npz (--depth mvs), colmap/, nerfstudio/
      render/                    render (RenderDir): map.png, mesh.png, points.png, trajectory.png,
                                 trajectory_error.png, depth_NNNNNN.png, flythrough.mp4,
                                 compare_trajectories.png, render.json

Example:
    >>> rd = RunDir("runs/kitchen")
    >>> t, T_wc = rd.read_trajectory()          # (N,), (N, 4, 4)
    >>> mesh = rd.map_dir().find_mesh()         # runs/kitchen/map/mesh.ply, or None
"""
from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvo.errors import InputError

# run folder (stvo-map run)
TRAJECTORY_FILE = "trajectory_tum.txt"
TRAJECTORY_VO_FILE = "trajectory_vo_tum.txt"  # the VO's poses before the global optimization (stvo.globalopt)
KEYFRAMES_FILE = "keyframes.npz"
KEYFRAMES_VO_FILE = "keyframes_vo.npz"  # the VO's keyframes before the global optimization (its input)
RUN_JSON = "run.json"
ATE_JSON = "ate.json"
CALIB_ESTIMATED_FILE = "calib_estimated.txt"
ERROR_LOG = "error.log"  # any command: the traceback of an unexpected error (the terminal gets one line)
# stvo-map colmap-check (into the run folder by default)
COLMAP_CHECK_JSON = "colmap_check.json"
COLMAP_TRAJECTORY_FILE = "colmap_trajectory_tum.txt"
COLMAP_SFM_DIR = "colmap_sfm"
# stvo-map render
REPORT_FILE = "report.html"
MAP_DIR = "map"  # stvo-map fuse's default output folder
RENDER_DIR = "render"  # stvo-map render's default output folder
# map folder (stvo-map fuse)
MESH_STEM = "mesh"  # mesh.ply / mesh.glb / mesh.obj
MESH_LOOKUP = ("ply", "obj", "glb")  # order a reader takes the first existing mesh in
POINTS_FILE = "points.ply"
CAMERAS_FILE = "cameras.glb"
MAP_JSON = "map.json"
DEPTHS_FILE = "depths.npz"  # fuse --depth mvs: refined keyframe depths and confidences
DEPTHS_KEYS = ("depth", "confidence", "method", "source_index")  # its arrays (stvo_map.mvs.KeyframeDepths.save)
COLMAP_DIR = "colmap"
NERFSTUDIO_DIR = "nerfstudio"
# render folder (stvo-map render)
RENDER_JSON = "render.json"
TRAJECTORY_PNG = "trajectory.png"
TRAJECTORY_ERROR_PNG = "trajectory_error.png"
VIDEO_FILE = "flythrough.mp4"
COMPARE_FILE = "compare_trajectories.png"
DEPTH_PNG_PREFIX = "depth_"  # depth_NNNNNN.png, NNNNNN = the keyframe's input frame index
MAP_RENDERS = ("map", "mesh", "points")  # render --what items drawn as <item>.png

# what each output is (the report's file list), by path relative to the run folder
OUTPUT_DESCRIPTIONS = {
    TRAJECTORY_FILE: "camera-to-world pose of every frame (TUM)",
    TRAJECTORY_VO_FILE: "the VO's poses before the global optimization (TUM)",
    KEYFRAMES_FILE: "keyframe poses, depths, images, intrinsics",
    KEYFRAMES_VO_FILE: "the VO's keyframes before the global optimization",
    RUN_JSON: "inputs, settings, timings, warnings of the run",
    ATE_JSON: "absolute trajectory error against the ground truth",
    COLMAP_CHECK_JSON: "COLMAP cross-check",
    COLMAP_TRAJECTORY_FILE: "COLMAP's trajectory",
    COLMAP_SFM_DIR: "COLMAP model of the cross-check",
    f"{MAP_DIR}/{MESH_STEM}.ply": "TSDF mesh (PLY)",
    f"{MAP_DIR}/{MESH_STEM}.glb": "TSDF mesh (glTF binary, y-up)",
    f"{MAP_DIR}/{MESH_STEM}.obj": "TSDF mesh (OBJ)",
    f"{MAP_DIR}/{POINTS_FILE}": "coloured point cloud",
    f"{MAP_DIR}/{CAMERAS_FILE}": "keyframe cameras and trajectory (glTF binary, y-up)",
    f"{MAP_DIR}/{MAP_JSON}": "map settings, counts, metrics",
    f"{MAP_DIR}/{COLMAP_DIR}": "COLMAP model of the keyframes",
    f"{MAP_DIR}/{NERFSTUDIO_DIR}": "nerfstudio dataset",
}


# what a damaged file raises inside numpy / zipfile / zlib when it is read
_DAMAGED_NPZ = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


def _reason(e: BaseException) -> str:
    text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text[:160]


def read_json(path: str | os.PathLike) -> dict | None:
    """A JSON file as a dict; None when absent. Raises InputError when unreadable, damaged
    (truncated, not UTF-8 text, not JSON) or not a JSON object."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: damaged or not a JSON file ({_reason(e)})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: not a record of this program (a JSON {type(obj).__name__}, not an object)")
    return obj


def read_npz(path: str | os.PathLike, keys: tuple[str, ...], what: str) -> dict:
    """The arrays ``keys`` (and any others) of an ``.npz`` file, read completely (so a truncated
    or corrupted member fails here, not later). Raises InputError naming the file and what is wrong:
    missing, damaged (truncated, not a zip archive, bad CRC), or of another kind (keys missing)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    if not zipfile.is_zipfile(path):
        raise InputError(f"{path}: damaged or not a {what} (not an .npz archive: {path.stat().st_size} bytes "
                         "without a zip directory)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise InputError(f"{path}: not a {what} (keys {missing} missing; it has {sorted(z.files)[:8]})")
            return {k: np.asarray(z[k]) for k in z.files}
    except InputError:
        raise
    except _DAMAGED_NPZ as e:
        raise InputError(f"{path}: damaged or not a {what} (an .npz archive): {_reason(e)}") from None


def mesh_file(fmt: str) -> str:
    """``"ply"`` -> ``"mesh.ply"``: the map folder's mesh in one format."""
    return f"{MESH_STEM}.{fmt}"


def depth_png(source_index: int) -> str:
    """Name of the inverse-depth image of the keyframe taken from input frame ``source_index``."""
    return f"{DEPTH_PNG_PREFIX}{int(source_index):06d}.png"


def _child(name: str, doc: str | None = None) -> property:
    """A read-only property: the path ``name`` inside the folder (``self.path``)."""
    return property(lambda self: self.path / name, doc=doc or f"``{name}`` in the folder.")


@dataclass(frozen=True)
class _Folder:
    """A folder of the layout (``path``, any path-like, stored as a :class:`~pathlib.Path`)."""

    path: Path

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))


class MapDir(_Folder):
    """The output folder of ``stvo-map fuse`` (default ``RUN_DIR/map``)."""

    def mesh(self, fmt: str) -> Path:
        return self.path / mesh_file(fmt)

    points = _child(POINTS_FILE)
    cameras = _child(CAMERAS_FILE)
    summary = _child(MAP_JSON)
    depths = _child(DEPTHS_FILE)
    colmap = _child(COLMAP_DIR)
    nerfstudio = _child(NERFSTUDIO_DIR)

    def find_mesh(self) -> Path | None:
        """The first existing mesh file (order :data:`MESH_LOOKUP`), or None."""
        return next((p for p in (self.mesh(f) for f in MESH_LOOKUP) if p.is_file()), None)

    def find_points(self) -> Path | None:
        return self.points if self.points.is_file() else None

    def read_summary(self) -> dict | None:
        """``map.json`` (settings, counts, metrics, ``scale``), or None without one."""
        return read_json(self.summary)

    def read_depths(self) -> dict:
        """``depths.npz`` of ``fuse --depth mvs``: ``depth``, ``confidence`` (K, H, W), ``method`` (K,),
        ``source_index`` (K,) and the others present (InputError when absent, damaged or another kind)."""
        z = read_npz(self.depths, DEPTHS_KEYS, "keyframe depth file")
        if z["depth"].ndim != 3 or z["confidence"].shape != z["depth"].shape or len(z["method"]) != len(z["depth"]):
            raise InputError(f"{self.depths}: not a keyframe depth file (depth {z['depth'].shape}, confidence "
                             f"{z['confidence'].shape}, {len(z['method'])} methods)")
        return z

    def scale(self) -> float:
        """The scale ``fuse --scale`` applied to the map (1 without a ``map.json``)."""
        return float((self.read_summary() or {}).get("scale", 1.0))


class RenderDir(_Folder):
    """The output folder of ``stvo-map render`` (default ``RUN_DIR/render``)."""

    record = _child(RENDER_JSON, '``render.json``: seconds, peak memory and warnings of the render.')

    def image(self, item: str) -> Path:
        """``map`` / ``mesh`` / ``points`` -> ``<item>.png``."""
        return self.path / f"{item}.png"

    def depth(self, source_index: int) -> Path:
        return self.path / depth_png(source_index)

    def depth_images(self) -> list[Path]:
        """The keyframe inverse-depth images present, in input-frame order."""
        return sorted(self.path.glob(f"{DEPTH_PNG_PREFIX}*.png"))

    trajectory = _child(TRAJECTORY_PNG)
    trajectory_error = _child(TRAJECTORY_ERROR_PNG)
    video = _child(VIDEO_FILE)
    compare = _child(COMPARE_FILE)

    def read_record(self) -> dict | None:
        return read_json(self.record)


class RunDir(_Folder):
    """A run folder (see the module docstring): its file paths and readers."""

    # files of stvo-map run
    trajectory = _child(TRAJECTORY_FILE)
    trajectory_vo = _child(TRAJECTORY_VO_FILE)
    keyframes = _child(KEYFRAMES_FILE)
    keyframes_vo = _child(KEYFRAMES_VO_FILE)
    info = _child(RUN_JSON, '``run.json``.')
    ate = _child(ATE_JSON)
    calib_estimated = _child(CALIB_ESTIMATED_FILE)

    # files of stvo-map colmap-check and render
    colmap_check = _child(COLMAP_CHECK_JSON)
    colmap_trajectory = _child(COLMAP_TRAJECTORY_FILE)
    colmap_sfm = _child(COLMAP_SFM_DIR)
    report = _child(REPORT_FILE)

    def map_dir(self, out: str | os.PathLike | None = None) -> MapDir:
        """The map folder: ``out`` when given (``fuse --out``), else ``RUN_DIR/map``."""
        return MapDir(Path(out) if out is not None else self.path / MAP_DIR)

    def render_dir(self, out: str | os.PathLike | None = None) -> RenderDir:
        """The render folder: ``out`` when given (``render --out``), else ``RUN_DIR/render``."""
        return RenderDir(Path(out) if out is not None else self.path / RENDER_DIR)

    # readers
    def read_info(self) -> dict | None:
        """``run.json`` as a dict, or None without one (InputError when unreadable)."""
        return read_json(self.info)

    def read_ate(self) -> dict | None:
        return read_json(self.ate)

    def read_colmap_check(self) -> dict | None:
        return read_json(self.colmap_check)

    def read_trajectory(self, vo: bool = False):
        """``(timestamps (N,), T_wc (N, 4, 4))`` of ``trajectory_tum.txt`` (``vo``: of
        ``trajectory_vo_tum.txt``, the VO's own poses); InputError when absent."""
        from stvo.data.trajectory_io import read_tum

        path = self.trajectory_vo if vo else self.trajectory
        if not path.is_file():
            raise InputError(f"{self.path}: no {path.name} (not a finished 'stvo-map run' folder)")
        t, T_wc = read_tum(path)  # InputError for a damaged / wrong-kind file
        if len(t) == 0:
            raise InputError(f"{path}: empty (no poses); the run that wrote it did not finish")
        return t, T_wc

    def read_colmap_trajectory(self):
        """``(timestamps, T_wc)`` of COLMAP's registered frames, or None before ``colmap-check``."""
        from stvo.data.trajectory_io import read_tum

        return read_tum(self.colmap_trajectory) if self.colmap_trajectory.is_file() else None

    def load_keyframes(self, vo: bool = False):
        """The run's :class:`~stvo.vo.keyframe_set.KeyframeSet` of ``keyframes.npz`` (``vo``: of
        ``keyframes_vo.npz``, the VO's own); InputError when absent, damaged (truncated, not an .npz
        archive) or another kind of file."""
        from stvo.vo.keyframe_set import KeyframeSet

        path = self.keyframes_vo if vo else self.keyframes
        if path.is_file() and not zipfile.is_zipfile(path):
            raise InputError(f"{path}: damaged or not a keyframe set (not an .npz archive: "
                             f"{path.stat().st_size} bytes without a zip directory)")
        try:
            return KeyframeSet.load(path)
        except InputError:
            raise
        except _DAMAGED_NPZ as e:
            raise InputError(f"{path}: damaged or not a keyframe set (an .npz archive): {_reason(e)}") from None
