"""EuRoC MAV: ``mav0/cam0/{data/*.png, data.csv, sensor.yaml}`` + body-frame ground truth.

``sensor.yaml`` gives the pinhole intrinsics ``[fu, fv, cu, cv]``, the radial-tangential
distortion ``[k1, k2, p1, p2]`` (undistorted by :mod:`stvo.data.preprocess`) and ``T_BS``, the
camera (sensor) pose in the body (IMU) frame. Ground truth describes the body: the camera pose is
``T_WC = T_WB T_BS``. It is read from ``groundtruth=`` (EuRoC csv or TUM file), else
``mav0/state_groundtruth_estimate0/data.csv``, else ``groundtruth_tum.txt`` / ``groundtruth.txt``
next to ``mav0``, and interpolated at every frame timestamp (nanoseconds -> seconds).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from stvo.data.calib import resolve_camera
from stvo.data.frame import FrameSource
from stvo.data.image_folder import check_same_size, list_images, read_image
from stvo.data.poses import MAX_TIME_DIFF, associate_poses
from stvo.data.preprocess import PreprocessConfig
from stvo.data.trajectory_io import NS_PER_S, read_euroc_csv, read_tum
from stvo.errors import InputError



def read_sensor_yaml(path: Path) -> dict:
    """Parse an EuRoC ``sensor.yaml`` (OpenCV-style ``%YAML:1.0`` header tolerated).

    Returns:
        dict with ``intrinsics (4,)``, ``distortion (4|5,)``, ``T_BS (4, 4)``, ``resolution (W, H)``.
    """
    if not path.is_file():
        raise InputError(f"EuRoC camera description not found: {path}")
    text = "\n".join(l for l in path.read_text().splitlines() if not l.startswith("%YAML"))
    try:
        d = yaml.safe_load(text)
        K = np.array(d["intrinsics"], np.float64).reshape(4)
        model = str(d.get("distortion_model", "radial-tangential"))
        dist = np.array(d.get("distortion_coefficients", []), np.float64).reshape(-1)
        T_BS = np.array(d["T_BS"]["data"], np.float64).reshape(4, 4)
        res = tuple(int(v) for v in d.get("resolution", (0, 0)))
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise InputError(f"malformed EuRoC camera description {path}: {e}") from e
    if model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise InputError(f"{path}: distortion model {model!r} is not supported (radial-tangential only)")
    return {"intrinsics": K, "distortion": dist, "T_BS": T_BS, "resolution": res}


def _root(path: Path) -> tuple[Path, Path]:
    """(sequence root, mav0 folder) for a path that is the root or ``mav0``."""
    if (path / "mav0").is_dir():
        return path, path / "mav0"
    return path.parent, path


class EurocSource(FrameSource):
    """An EuRoC MAV sequence (one camera).

    Args:
        path: sequence folder (containing ``mav0``) or the ``mav0`` folder.
        camera: ``"cam0"`` or ``"cam1"``.
        groundtruth: optional ground-truth file (EuRoC csv or TUM, body frame).
        calib, intrinsics, start, end, stride, preprocess: see :func:`stvo.data.open_input`.
    """

    name = "euroc"

    def __init__(self, path, *, camera: str = "cam0", groundtruth=None, calib=None, intrinsics=None,
                 start: int = 0, end: int | None = None, stride: int = 1,
                 preprocess: PreprocessConfig | None = None) -> None:
        root, mav0 = _root(Path(path))
        cam = mav0 / camera
        if not (cam / "data").is_dir():
            raise InputError(f"EuRoC sequence {root} has no {camera}/data folder")
        csv = cam / "data.csv"
        if csv.is_file():
            ns, names = [], []
            for line in csv.read_text().splitlines():
                if not line.strip() or line.startswith("#"):
                    continue
                a, b = (s.strip() for s in line.split(",")[:2])
                ns.append(int(a))
                names.append(b)
            self.files = [cam / "data" / n for n in names]
        else:
            self.files = list_images(cam / "data")
            ns = [int(p.stem) for p in self.files]
        if not self.files:
            raise InputError(f"no images in {cam / 'data'}")
        missing = [f for f in self.files if not f.is_file()]
        if missing:
            raise InputError(f"{len(missing)} images listed in {csv} are missing, e.g. {missing[0]}")
        self.timestamps_ns = np.array(ns, np.int64)
        size = check_same_size(self.files)
        sensor = read_sensor_yaml(cam / "sensor.yaml")
        self.T_BS = sensor["T_BS"]
        K, dist = resolve_camera(calib, intrinsics, default=(sensor["intrinsics"], sensor["distortion"]))
        ts = self.timestamps_ns.astype(np.float64) / NS_PER_S
        gt = self._find_groundtruth(root, mav0, groundtruth)
        T = None
        if gt is not None:
            gt_ts, T_WB = read_euroc_csv(gt) if gt.suffix == ".csv" else read_tum(gt)
            T, _ = associate_poses(ts, gt_ts, T_WB @ self.T_BS, max_diff=MAX_TIME_DIFF)  # 200 Hz ground truth: ~5 ms gaps
        self._setup(root, native_size=size, native_intrinsics=K, distortion=dist, raw_timestamps=ts,
                    raw_T_wc=T, start=start, end=end, stride=stride, preprocess=preprocess)

    @staticmethod
    def _find_groundtruth(root: Path, mav0: Path, given) -> Path | None:
        if given is not None:
            return Path(given)
        for cand in (mav0 / "state_groundtruth_estimate0" / "data.csv", root / "groundtruth_tum.txt",
                     root / "groundtruth.txt"):
            if cand.is_file():
                return cand
        return None

    def _load_image(self, raw_index: int) -> np.ndarray:
        return read_image(self.files[raw_index])
