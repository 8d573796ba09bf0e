"""Real training and validation scenes from benchmark sequences with ground truth, and their split.

Each entry of ``data.real`` names one sequence and the frames of it that train and that validate::

    real_root: /data/benchmarks          # entries' paths are relative to it (relative: to the current folder)
    real:
      - {name: tartanair_p000, kind: tartanair, path: tartanair/P000_320x240, train: [0, 60], val: [60, 100]}
      - {name: 7scenes, kind: tum, path: 7scenes/seq_0000_0399, train: [0, 240], val: [240, 400]}
      - {name: kitti_07, kind: kitti, path: kitti/sequences/07, train: [0, 160]}
      - {name: kitti_06, kind: kitti, path: kitti/sequences/06, val: [0, 51]}
      - {name: kitti_07, kind: kitti, path: kitti/sequences/07, train: [0, 160], depth_labels: outputs/labels/kitti_07}
      - {name: iphone, kind: labels, path: outputs/labels/iphone, train: [0, 64]}

``train`` / ``val`` are half-open ranges ``[start, end)`` of the sequence's own frame indices; the
two ranges of an entry must not overlap, and no sequence may be named twice (:func:`parse_entries`
raises :class:`stvo.errors.InputError`). The frames a training scene actually holds (its
``frame_ids``) are what the trainer records as trained; validation never sees them.

How each kind is labelled (no person involved):

* ``tartanair``: rendered RGB, metric depth and poses (:class:`stvo.data.tartanair.TartanAirSource`).
* ``tum`` (the 7-Scenes layout): the depth is from the Kinect's depth camera, which is not
  registered to the colour camera, and exists for every 5th frame only. Training and validation clips use
  the frames with depth; the depth is re-sampled into the colour camera assuming both cameras share the
  optical centre and axis (the Kinect's ~2.5 cm baseline is ignored: at 1-3 m that misplaces a
  depth sample by 1-3 % of the width at depth edges). The colour camera is modelled with focal
  ``colour_focal`` (default :data:`KINECT_COLOUR_FOCAL`) and the depth camera with ``depth_focal``
  (default :data:`KINECT_DEPTH_FOCAL`); both share the principal point. Colour pixels whose ray
  falls outside the depth image have no depth (masked in the flow loss).
* ``kitti``: ground-truth poses only (no depth without stereo or LiDAR). The clips train the pose
  loss only (the flow loss has no valid pixel; the residual loss still applies). For the frame
  graph and the scale normalisation a nominal depth is used: the road plane seen from the camera's
  mounting height (:data:`KITTI_CAMERA_HEIGHT`) below the horizon, infinity above it. It never
  serves as a flow target. With ``depth_labels: DIR`` (a label folder of ``stvo-map labels`` made
  with the ground-truth poses, :mod:`stvo.io.label_dir`) the labels replace it: their depth is the
  flow target where it is non-zero (the flow loss is masked where it is 0); the frame graph and the
  scale fallback keep the road plane.
* ``labels``: a capture read entirely from a label folder (``path``): its source images (cropped
  and resized to the labels' size as the label generation did), poses, intrinsics and depth (0 = no
  label, masked). ``train`` / ``val`` index the sequence's frames as the folder's record lists them.
  The frame graph uses each frame's labels with its median label depth where it has none.

``depth_labels`` and a ``labels`` entry's ``path`` are label folders, outputs rather than data:
relative paths are relative to the current folder, not to ``real_root``. The label folder's record
(``labels.json``) enters the cache stamp of the scene's frame graph.

Images are stored at a reduced size (:func:`storage_scale`): the smallest scale at which the
training crop fits twice in each direction, never upsampled.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stvo.errors import InputError
from stvo.geom.projective import scale_intrinsics
from stvo.utils.atomic import atomic_path

KINDS = ("tartanair", "tum", "kitti", "labels")
KINECT_DEPTH_FOCAL = 585.0  # 7-Scenes: the dataset's published calibration (the depth camera)
KINECT_COLOUR_FOCAL = 525.0  # the Kinect v1 colour camera's commonly used focal length (7-Scenes publishes none)
KITTI_CAMERA_HEIGHT = 1.65  # metres: KITTI's camera mounting height above the road (KITTI setup description)
STORAGE_CROP_FACTOR = 2.0  # stored scenes are at least this many training crops high and wide (room for scale/crop)
GRAPH_CACHE_VERSION = 1  # bump when a real scene's frame graph changes definition
# Ground-truth KITTI poses and the poses a label folder holds must agree to this (metres, per frame):
# the folder's TUM file keeps 9 significant digits, and a folder made with other poses (COLMAP's
# scale) would give depth in other units.
LABEL_POSE_TOLERANCE_M = 1e-4


@dataclass
class RealEntry:
    """One sequence of ``data.real`` (see the module docstring)."""

    name: str
    kind: str
    path: Path
    train: tuple[int, int] | None
    val: tuple[int, int] | None
    colour_focal: float = KINECT_COLOUR_FOCAL
    depth_focal: float = KINECT_DEPTH_FOCAL
    depth_labels: Path | None = None

    def frames(self, split: str) -> tuple[int, int] | None:
        return self.train if split == "train" else self.val


def _range(value, where: str) -> tuple[int, int] | None:
    if value is None:
        return None
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value) or not 0 <= value[0] < value[1]):
        raise InputError(f"{where} must be [start, end) frame indices with 0 <= start < end, got {value!r}")
    return int(value[0]), int(value[1])


def resolve_root(real_root: str) -> Path:
    """The folder that ``data.real`` paths are relative to (relative roots: to the current folder)."""
    return Path(real_root).expanduser()


def parse_entries(raw: list, real_root: str) -> list[RealEntry]:
    """``data.real`` as :class:`RealEntry` objects (checked: kinds, ranges, overlaps, names)."""
    root = resolve_root(real_root)
    out: list[RealEntry] = []
    names = set()
    for k, e in enumerate(raw or []):
        where = f"data.real[{k}]"
        if not isinstance(e, dict):
            raise InputError(f"{where} must be a mapping with name, kind, path, train and/or val")
        unknown = set(e) - {"name", "kind", "path", "train", "val", "colour_focal", "depth_focal", "depth_labels"}
        if unknown:
            raise InputError(f"{where}: unknown keys {sorted(unknown)}")
        for key in ("name", "kind", "path"):
            if not isinstance(e.get(key), str) or not e[key]:
                raise InputError(f"{where}.{key} must be a non-empty string")
        if e["kind"] not in KINDS:
            raise InputError(f"{where}.kind must be one of {KINDS}, got {e['kind']!r}")
        if e["name"] in names:
            raise InputError(f"{where}: sequence name {e['name']!r} is used twice")
        names.add(e["name"])
        tr, va = _range(e.get("train"), f"{where}.train"), _range(e.get("val"), f"{where}.val")
        if tr is None and va is None:
            raise InputError(f"{where} has neither train nor val frames")
        if tr and va and tr[0] < va[1] and va[0] < tr[1]:
            raise InputError(f"{where}: train frames {list(tr)} overlap validation frames {list(va)}")
        labels = e.get("depth_labels")
        if labels is not None and (e["kind"] != "kitti" or not isinstance(labels, str) or not labels):
            raise InputError(f"{where}.depth_labels: a label folder path, on a 'kitti' entry only "
                             f"(a capture labelled entirely: kind 'labels'), got {labels!r} on kind {e['kind']!r}")
        path = Path(e["path"]).expanduser()
        if e["kind"] != "labels" and not path.is_absolute():  # label folders: relative to the current folder
            path = root / path
        out.append(RealEntry(e["name"], e["kind"], path, tr, va,
                             float(e.get("colour_focal", KINECT_COLOUR_FOCAL)),
                             float(e.get("depth_focal", KINECT_DEPTH_FOCAL)),
                             None if labels is None else Path(labels).expanduser()))
    paths = [e.path.resolve() for e in out]
    for a in range(len(out)):
        for b in range(a + 1, len(out)):
            if paths[a] == paths[b]:
                raise InputError(f"data.real: {out[a].name!r} and {out[b].name!r} are the same sequence; "
                                 "give one entry both train and val ranges")
    return out


def check_available(entries: list[RealEntry], real_root: str) -> None:
    """A clear error when a sequence folder is absent."""
    for e in entries:
        if e.kind == "labels" and not e.path.is_dir():
            raise InputError(f"label folder of {e.name!r} not found at {e.path} (relative paths: to the current "
                             "folder; make it with 'stvo-map labels')")
        if not e.path.is_dir():
            raise InputError(f"real training sequence {e.name!r} not found at {e.path} "
                             f"(data.real_root = {real_root!r}; set it to the folder that holds the sequences)")
        if e.depth_labels is not None and not e.depth_labels.is_dir():
            raise InputError(f"depth_labels of {e.name!r} not found at {e.depth_labels} (relative paths: to the "
                             "current folder; make it with 'stvo-map labels')")


def storage_scale(size_hw: tuple[int, int], crop_hw: tuple[int, int]) -> float:
    """Resize factor of a stored scene: the crop fits :data:`STORAGE_CROP_FACTOR` times, never upsampled."""
    h, w = size_hw
    return min(1.0, max(STORAGE_CROP_FACTOR * crop_hw[0] / h, STORAGE_CROP_FACTOR * crop_hw[1] / w))


def colour_depth_from_depth_camera(depth: np.ndarray, cx: float, cy: float, colour_focal: float,
                                   depth_focal: float) -> np.ndarray:
    """Depth camera image re-sampled into the colour camera (shared centre, axis and principal point).

    A colour pixel ``u`` looks along ``(u - cx) / f_colour``, which the depth camera sees at
    ``cx + f_depth (u - cx) / f_colour``; z-depth is unchanged by an intrinsics change.

    Args:
        depth: ``(H, W)`` float32 metres from the depth camera (0 invalid).
    Returns:
        ``(H, W)`` float32 at the colour camera's pixels (0 where the ray leaves the depth image).
    """
    h, w = depth.shape
    r = depth_focal / colour_focal
    u = (np.arange(w, dtype=np.float32) - cx) * r + cx
    v = (np.arange(h, dtype=np.float32) - cy) * r + cy
    mx, my = (m.astype(np.float32) for m in np.meshgrid(u, v))
    return cv2.remap(depth.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0.0)


def ground_plane_depth(K: np.ndarray, h: int, w: int, height_m: float = KITTI_CAMERA_HEIGHT) -> np.ndarray:
    """``(h, w)`` depth of a level road plane ``height_m`` below the camera (0 at and above the horizon)."""
    fy, cy = float(K[1]), float(K[3])
    dv = np.arange(h, dtype=np.float64) - cy
    z = np.where(dv > 0.5, fy * height_m / np.maximum(dv, 0.5), 0.0)
    return np.repeat(z[:, None], w, axis=1).astype(np.float32)


def _resize(images: np.ndarray, depths: np.ndarray, K: np.ndarray, s: float):
    if s >= 1.0:
        return images, depths, K
    h0, w0 = images.shape[1:3]
    w1, h1 = max(8, int(round(w0 * s))), max(8, int(round(h0 * s)))
    imgs = np.stack([cv2.resize(im, (w1, h1), interpolation=cv2.INTER_AREA) for im in images])
    deps = np.stack([cv2.resize(d, (w1, h1), interpolation=cv2.INTER_NEAREST) for d in depths])
    return imgs, deps, scale_intrinsics(np.asarray(K, np.float64), w1 / w0, h1 / h0)


def _graph_cache(cache_dir, e: RealEntry, ids: np.ndarray, shape) -> Path | None:
    from stvo.io.label_dir import record_digest

    if cache_dir is None:
        return None
    stamp = f"{e.path.resolve()}|{e.kind}|{ids.tolist()}|{shape}|{e.colour_focal}|{e.depth_focal}|v{GRAPH_CACHE_VERSION}"
    labels = e.depth_labels if e.depth_labels is not None else e.path if e.kind == "labels" else None
    if labels is not None:  # the label folder's record: another labelling is another scene
        stamp += f"|labels:{Path(labels).resolve()}|{record_digest(labels)}"
    return Path(cache_dir) / "graphs" / f"real_{hashlib.sha1(stamp.encode()).hexdigest()[:16]}.npy"


def load_real_scene(e: RealEntry, split: str, crop_hw: tuple[int, int], cache_dir=None):
    """The :class:`stvo.train.scenes.Scene` of ``e``'s ``split`` frames (None when it has none).

    Args:
        e: the sequence.
        split: ``"train"`` or ``"val"``.
        crop_hw: the training crop ``(H, W)`` (sets the storage size, :func:`storage_scale`).
    """
    from stvo.data.kitti import KittiSource
    from stvo.data.tartanair import TartanAirSource
    from stvo.data.tum import TumSource
    from stvo.train.scenes import MIN_SCENE_FRAMES, Scene

    rng_ = e.frames(split)
    if rng_ is None:
        return None
    start, end = rng_
    scale_disp = 0.0
    if e.kind == "tartanair":
        src = TartanAirSource(e.path, depth=True, start=start, end=end)
        ids = np.asarray(src.source_indices, np.int64)
        frames = [src[i] for i in range(len(src))]
        depths = np.stack([f.depth for f in frames]).astype(np.float32)
        K = np.asarray(src.intrinsics, np.float64)
    elif e.kind == "tum":
        src = TumSource(e.path, depth=True, start=start, end=end)
        if src.depth_files is None:
            raise InputError(f"real sequence {e.name!r} ({e.path}) has no depth.txt")
        ids_all = np.asarray(src.source_indices, np.int64)
        # the frames with depth only (training and validation clips alike): the frame graph and the
        # flow targets need depth; the VO evaluation of the held-out range still reads every frame
        keep = [i for i, raw in enumerate(ids_all) if src.depth_files[int(raw)] is not None]
        ids = ids_all[keep]
        frames = [src[i] for i in keep]
        K0 = np.asarray(src.intrinsics, np.float64)
        K = np.array([e.colour_focal, e.colour_focal, K0[2], K0[3]], np.float64)
        depths = np.stack([colour_depth_from_depth_camera(f.depth, K0[2], K0[3], e.colour_focal, e.depth_focal)
                           if f.depth is not None else np.zeros(f.image.shape[:2], np.float32)
                           for f in frames]).astype(np.float32)
    elif e.kind == "labels":
        return _label_scene(e, split, start, end, cache_dir)
    else:
        src = KittiSource(e.path, start=start, end=end)
        ids = np.asarray(src.source_indices, np.int64)
        frames = [src[i] for i in range(len(src))]
        K = np.asarray(src.intrinsics, np.float64)
        depths = np.zeros((len(frames),) + frames[0].image.shape[:2], np.float32)
    if any(f.T_wc is None for f in frames):
        raise InputError(f"real sequence {e.name!r} ({e.path}) lacks ground-truth poses for some frames")
    if len(frames) < MIN_SCENE_FRAMES:
        raise InputError(f"real sequence {e.name!r}: {len(frames)} {split} frames, need at least {MIN_SCENE_FRAMES}")
    images = np.stack([f.image if f.image.ndim == 3 else np.repeat(f.image[..., None], 3, axis=-1) for f in frames])
    T_wc = np.stack([f.T_wc for f in frames]).astype(np.float64)
    images, depths, K = _resize(images, depths, K, storage_scale(images.shape[1:3], crop_hw))
    graph_depths = depths
    if e.kind == "kitti":
        plane = ground_plane_depth(K, *images.shape[1:3])
        graph_depths = np.broadcast_to(plane, depths.shape)
        scale_disp = float((1.0 / plane[plane > 0]).mean())
        if e.depth_labels is not None:
            depths = _kitti_labels(e, ids, T_wc, K, images.shape[1:3])
    graph = _scene_graph(cache_dir, e, ids, images.shape[1:3], T_wc, graph_depths, K)
    return Scene(f"{e.name}:{split}", images, depths, T_wc, K, graph, frame_ids=ids, scale_disp=scale_disp)


def _scene_graph(cache_dir, e: RealEntry, ids: np.ndarray, shape, T_wc: np.ndarray, graph_depths: np.ndarray,
                 K: np.ndarray) -> np.ndarray:
    """The scene's frame graph (:func:`stvo.train.scenes.frame_graph` of ``graph_depths`` ``(N, H, W)``),
    read from the cache (:func:`_graph_cache`) or computed and cached atomically."""
    from stvo.train.scenes import frame_graph

    cache = _graph_cache(cache_dir, e, ids, shape)
    graph = np.load(cache) if cache is not None and cache.is_file() else None
    if graph is None or graph.shape != (len(ids), len(ids)):
        graph = frame_graph(T_wc, np.ascontiguousarray(graph_depths), K, shape[1])
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(cache, suffix=".npy") as tmp:
                np.save(tmp, graph)
    return graph


def _kitti_labels(e: RealEntry, ids: np.ndarray, T_wc: np.ndarray, K: np.ndarray, size_hw) -> np.ndarray:
    """``(N, H, W)`` label depth of KITTI frames ``ids`` from ``e.depth_labels`` (0 where none),
    checked: made with these poses, at this storage size and camera."""
    from stvo.io.label_dir import read_labels

    lab = read_labels(e.depth_labels)
    where = f"depth_labels of {e.name!r} ({e.depth_labels})"
    if lab.record.get("pose_source") != "gt":
        raise InputError(f"{where}: made with {lab.record.get('pose_source')!r} poses; a kitti entry's labels must "
                         "be made with the ground-truth poses (--poses gt), else their depth is in other units")
    if lab.size != tuple(size_hw) or not np.allclose(lab.intrinsics, K, rtol=1e-6, atol=1e-6):
        raise InputError(f"{where}: labels of size {lab.size[1]}x{lab.size[0]} with intrinsics "
                         f"{[round(float(v), 3) for v in lab.intrinsics]}, but the training stores the sequence at "
                         f"{size_hw[1]}x{size_hw[0]} with {[round(float(v), 3) for v in K]} (remake them with "
                         "--crop set to data.image_size)")
    pos = {int(f): k for k, f in enumerate(lab.frames)}
    common = [(m, pos[int(f)]) for m, f in enumerate(ids) if int(f) in pos]
    if common:
        m, k = (np.asarray(v) for v in zip(*common))
        gap = np.linalg.norm(lab.T_wc[k, :3, 3] - T_wc[m, :3, 3], axis=1).max()
        if gap > LABEL_POSE_TOLERANCE_M:
            raise InputError(f"{where}: its poses differ from the sequence's ground truth by up to {gap:.3g} m "
                             "(labels of another sequence?)")
    return lab.depth_of(ids)


def _label_scene(e: RealEntry, split: str, start: int, end: int, cache_dir):
    """The scene of a ``kind: labels`` entry: frames ``[start, end)`` of its label folder."""
    from stvo.data.image_folder import read_image
    from stvo.io.label_dir import read_labels
    from stvo.train.scenes import MIN_SCENE_FRAMES, Scene

    lab = read_labels(e.path)
    sel = np.flatnonzero((lab.frames >= start) & (lab.frames < end))
    if len(sel) < MIN_SCENE_FRAMES:
        raise InputError(f"real sequence {e.name!r}: {len(sel)} {split} frames in its label folder {e.path} "
                         f"(frames {int(lab.frames.min())}-{int(lab.frames.max())}), need at least {MIN_SCENE_FRAMES}")
    H, W = lab.size
    crop = lab.record.get("source_size")
    images = []
    for k in sel:
        path = Path(lab.image_paths[k])
        if not path.is_file():
            raise InputError(f"real sequence {e.name!r}: source image {path} of its label folder is missing")
        im = read_image(path)
        im = im if im.ndim == 3 else np.repeat(im[..., None], 3, axis=-1)
        if crop is not None:  # the reader's bottom / right crop the labels were made after
            im = im[:int(crop[0]), :int(crop[1])]
        if im.shape[:2] != (H, W):
            im = cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA)
        images.append(im)
    images = np.stack(images)
    depths = lab.depths[sel]
    ids = lab.frames[sel]
    T_wc = lab.T_wc[sel]
    has = depths > 0
    if not has.any():
        raise InputError(f"real sequence {e.name!r}: its label folder {e.path} has no label in frames [{start}, {end})")
    # the frame graph needs depth everywhere: each frame's median label where it has none
    med = np.array([np.median(d[d > 0]) if (d > 0).any() else np.median(depths[has]) for d in depths], np.float32)
    graph_depths = np.where(has, depths, med[:, None, None])
    graph = _scene_graph(cache_dir, e, ids, images.shape[1:3], T_wc, graph_depths, lab.intrinsics)
    scale_disp = float((1.0 / depths[has]).mean())
    return Scene(f"{e.name}:{split}", images, depths, T_wc, lab.intrinsics.copy(), graph, frame_ids=ids,
                 scale_disp=scale_disp)


def load_real(entries: list[RealEntry], split: str, crop_hw: tuple[int, int], cache_dir=None) -> list:
    """The scenes of every entry with frames in ``split``."""
    out = []
    for e in entries:
        s = load_real_scene(e, split, crop_hw, cache_dir)
        if s is not None:
            out.append(s)
    return out


def trained_frames(scenes: list) -> dict:
    """``{sequence name: [frame indices]}`` of real training scenes (what the checkpoint records)."""
    return {s.name.rsplit(":", 1)[0]: [int(i) for i in s.frame_ids] for s in scenes if s.frame_ids is not None}


def val_frames(entries: list[RealEntry]) -> dict:
    """``{sequence name: [frame indices]}`` of the validation ranges (every frame of each range)."""
    return {e.name: list(range(*e.val)) for e in entries if e.val is not None}


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    dst.symlink_to(src.resolve())


def _data_lines(path: Path) -> tuple[list[str], list[str]]:
    """``(comment lines, data lines)`` of a TUM-style list file."""
    lines = path.read_text().splitlines()
    return [ln for ln in lines if ln.startswith("#")], [ln for ln in lines if ln.strip() and not ln.startswith("#")]


def write_view(e: RealEntry, split: str, out_dir) -> Path:
    """A folder in the sequence's own layout holding only ``e``'s ``split`` frames (images linked, not
    copied; ground truth cut to the same frames), for ``stvo-map run`` to read as any sequence.

    Returns:
        the folder to pass to ``stvo-map run`` (KITTI: ``out_dir/sequences/<name>``).
    """
    rng_ = e.frames(split)
    if rng_ is None:
        raise InputError(f"real sequence {e.name!r} has no {split} frames")
    if e.kind == "labels":
        raise InputError(f"real sequence {e.name!r} is a label folder, not a sequence 'stvo-map run' reads; "
                         "evaluate on the capture it was made from")
    a, b = rng_
    out = Path(out_dir)
    if e.kind == "tartanair":
        files = sorted((e.path / "image_left").iterdir())
        poses = [ln for ln in (e.path / "pose_left.txt").read_text().splitlines() if ln.strip()]
        if b > len(files):
            raise InputError(f"{e.name}: {split} frames [{a}, {b}) but the sequence has {len(files)}")
        img = out / "image_left"
        if img.is_dir():
            for f in img.iterdir():
                f.unlink()
        for f in files[a:b]:
            _link(f, img / f.name)
        for extra in ("calib.txt", "times.txt"):
            if (e.path / extra).is_file():
                rows = [ln for ln in (e.path / extra).read_text().splitlines() if ln.strip()]
                (out / extra).write_text("\n".join(rows[a:b] if extra == "times.txt" else rows) + "\n")
        (out / "pose_left.txt").write_text("\n".join(poses[a:b]) + "\n")
        return out
    if e.kind == "tum":
        out.mkdir(parents=True, exist_ok=True)
        head, rows = _data_lines(e.path / "rgb.txt")
        if b > len(rows):
            raise InputError(f"{e.name}: {split} frames [{a}, {b}) but the sequence has {len(rows)}")
        (out / "rgb.txt").write_text("\n".join(head + rows[a:b]) + "\n")
        for name in ("groundtruth.txt", "calib.txt", "calibration.txt"):
            if (e.path / name).is_file():
                _link(e.path / name, out / name)
        _link(e.path / "rgb", out / "rgb")
        return out
    seq = out / "sequences" / e.path.name
    files = sorted((e.path / "image_0").iterdir()) if (e.path / "image_0").is_dir() else sorted((e.path / "image_2").iterdir())
    if b > len(files):
        raise InputError(f"{e.name}: {split} frames [{a}, {b}) but the sequence has {len(files)}")
    img = seq / files[0].parent.name
    if img.is_dir():
        for f in img.iterdir():
            f.unlink()
    for f in files[a:b]:
        _link(f, img / f.name)
    _link(e.path / "calib.txt", seq / "calib.txt")
    if (e.path / "times.txt").is_file():
        rows = [ln for ln in (e.path / "times.txt").read_text().splitlines() if ln.strip()]
        (seq / "times.txt").write_text("\n".join(rows[a:b]) + "\n")
    gt = e.path.parent.parent / "poses" / f"{e.path.name}.txt"
    if gt.is_file():
        rows = [ln for ln in gt.read_text().splitlines() if ln.strip()]
        (out / "poses").mkdir(parents=True, exist_ok=True)
        (out / "poses" / gt.name).write_text("\n".join(rows[a:b]) + "\n")
    return seq
