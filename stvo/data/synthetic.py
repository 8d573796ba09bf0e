"""Procedural synthetic RGB-D sequences rendered with Open3D ray casting.

:func:`render_sequence` builds a random room or corridor (:mod:`stvo.data.scenes`) textured with
periodic procedural or image textures (:mod:`stvo.data.textures`), moves a camera along a smooth
random trajectory (:mod:`stvo.data.trajectories`) and renders BGR images, metric z-depth and
camera-to-world poses. Everything is a pure function of :class:`SynthConfig` (same seed ->
bit-identical frames).

Rendering: rays are built here (not with ``create_rays_pinhole``) as ``o = C``,
``d = R_wc [(u - cx) / fx, (v - cy) / fy, 1]`` for every pixel centre ``(u, v)`` (OpenCV
convention), so Open3D's ``t_hit`` - measured in units of the (non-normalised) direction - is
exactly the z-depth. Surfaces are Lambertian (albedo x (ambient + diffuse |n . l|), a fixed
directional light), textured in object coordinates with tri-planar mapping and mip-mapped
trilinear lookups, so a surface point has the same colour in every frame up to the global
exposure gain and sensor noise. Optional: per-frame exposure variation, motion blur (averaging
renders inside the shutter interval), Gaussian sensor noise.

World frame: x right, y down (gravity +y), z forward, floor at y = 0 (see :mod:`stvo.data.scenes`).
Poses ``T_wc`` use OpenCV camera axes.

Writers: :func:`write_tartanair` (TartanAir layout, poses in NED) and :func:`write_video` (a video
+ ``calib.txt`` + TUM ``groundtruth.txt``); both also write the scene mesh ``scene_mesh.ply``.
"""
from __future__ import annotations

import os
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from tqdm import tqdm

from stvo.data.calib import write_calib
from stvo.data.scenes import CLEARANCE, SCENES, Scene, build_scene
from stvo.data.textures import DEFAULT_TEXTURE_SIZE, KINDS, TextureAtlas, image_texture, make_procedural
from stvo.data.trajectories import TRAJECTORIES, make_trajectory
from stvo.errors import InputError
from stvo.utils.atomic import atomic_dir, atomic_path

FOCAL_FACTOR = 0.6  # default fx = fy = 0.6 * width: ~80 degrees horizontal field of view
AMBIENT = 0.45  # ambient light share
DIFFUSE = 0.6  # directional light share (albedo * (AMBIENT + DIFFUSE |n.l|), peak 1.05)
MIN_COS = 0.2  # grazing-angle clamp for the texture footprint (mip level) estimate
EXPOSURE_FREQ = (0.05, 0.3)  # Hz range of the smooth exposure-gain variation
INVALID_ID = o3d.t.geometry.RaycastingScene.INVALID_ID
NOISE_STREAM = 7  # seed-sequence key of the sensor-noise generators (frame i: [seed, 7, i])
RENDER_THREADS = 2  # frames in flight: numpy and Open3D release the GIL for most of a frame


@dataclass
class SynthConfig:
    """Synthetic sequence parameters (all defaults documented; everything is seeded).

    Attributes:
        scene: ``"room"`` or ``"corridor"``.
        trajectory: ``"handheld"``, ``"forward"``, ``"rotation"`` or ``"pause"``.
        frames: number of frames.
        height, width: image size in pixels.
        seed: random seed (scene, textures, trajectory, exposure, noise).
        fx, fy, cx, cy: intrinsics (default: ``0.6 W`` focal, centre ``((W-1)/2, (H-1)/2)``).
        fps: frame rate (timestamps ``i / fps``; speeds of the trajectory are per second).
        n_objects: objects in the scene (default: 12 in a room, one per 1.2 m of corridor).
        texture_size: texels per texture tile side (power of two).
        texture_dir: optional folder of images to sample textures from.
        image_texture_fraction: share of surfaces using image textures when ``texture_dir`` is set.
        exposure_variation: relative amplitude of the smooth per-frame exposure gain (0 = off).
        motion_blur: renders averaged per frame inside the shutter (0 or 1 = off).
        shutter: exposure time as a fraction of the frame interval (for motion blur).
        noise_sigma: Gaussian sensor noise standard deviation in grey levels (0 = off).
    """

    scene: str = "room"
    trajectory: str = "handheld"
    frames: int = 120
    height: int = 240
    width: int = 320
    seed: int = 0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    fps: float = 30.0
    n_objects: int | None = None
    texture_size: int = DEFAULT_TEXTURE_SIZE
    texture_dir: str | None = None
    image_texture_fraction: float = 0.5
    exposure_variation: float = 0.05
    motion_blur: int = 0
    shutter: float = 0.5
    noise_sigma: float = 1.0

    def intrinsics(self) -> np.ndarray:
        """``(4,)`` ``fx fy cx cy``."""
        f = FOCAL_FACTOR * self.width
        return np.array([
            self.fx if self.fx is not None else f,
            self.fy if self.fy is not None else (self.fx if self.fx is not None else f),
            self.cx if self.cx is not None else (self.width - 1) / 2.0,
            self.cy if self.cy is not None else (self.height - 1) / 2.0,
        ], dtype=np.float64)

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise InputError(f"unknown scene {self.scene!r}; choose one of {', '.join(SCENES)}")
        if self.trajectory not in TRAJECTORIES:
            raise InputError(f"unknown trajectory {self.trajectory!r}; choose one of {', '.join(TRAJECTORIES)}")
        if self.frames < 1:
            raise InputError(f"frames must be >= 1, got {self.frames}")
        if self.width < 8 or self.height < 8:
            raise InputError(f"image size must be at least 8x8, got {self.width}x{self.height}")
        if self.fps <= 0:
            raise InputError(f"fps must be positive, got {self.fps}")
        if self.texture_size < 16 or self.texture_size & (self.texture_size - 1):
            raise InputError(f"texture_size must be a power of two >= 16, got {self.texture_size}")
        if self.texture_dir is not None and not Path(self.texture_dir).is_dir():
            raise InputError(f"texture folder not found: {self.texture_dir}")


@dataclass
class SyntheticSequence:
    """A rendered sequence with its ground truth.

    Attributes:
        images: ``(N, H, W, 3)`` uint8 BGR.
        depths: ``(N, H, W)`` float32 metric z-depth (0 where a ray hits nothing).
        T_wc: ``(N, 4, 4)`` float64 camera-to-world, OpenCV camera axes.
        intrinsics: ``(4,)`` float64 ``fx fy cx cy``.
        timestamps: ``(N,)`` float64 seconds (``i / fps``).
        mesh_vertices: ``(V, 3)`` float64 scene geometry, world frame.
        mesh_faces: ``(F, 3)`` int64.
        mesh_vertex_colors: ``(V, 3)`` uint8 **RGB**, the mean texture colour of each object.
        face_object: ``(F,)`` int64 object index of each face.
        config: the :class:`SynthConfig` used.
    """

    images: np.ndarray
    depths: np.ndarray
    T_wc: np.ndarray
    intrinsics: np.ndarray
    timestamps: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    mesh_vertex_colors: np.ndarray | None = None
    face_object: np.ndarray | None = None
    config: SynthConfig = field(default_factory=SynthConfig)

    def __len__(self) -> int:
        return len(self.images)


def _sub_rngs(seed: int, n: int) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


def _make_textures(cfg: SynthConfig, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    images = []
    if cfg.texture_dir is not None:
        from stvo.data.image_folder import list_images, read_image

        files = list_images(cfg.texture_dir)
        if not files:
            raise InputError(f"no images in texture folder {cfg.texture_dir}")
        images = files
    out = []
    for _ in range(n):
        if images and rng.random() < cfg.image_texture_fraction:
            img = read_image(images[int(rng.integers(len(images)))])
            from stvo.data.preprocess import to_bgr

            out.append(image_texture(to_bgr(img), rng, cfg.texture_size))
        else:
            out.append(make_procedural(str(rng.choice(KINDS)), rng, cfg.texture_size))
    return out


class Renderer:
    """Ray-casting renderer of one :class:`~stvo.data.scenes.Scene` for one camera.

    Everything that is constant per triangle (texture, tri-planar texel coordinates of its three
    vertices, texels per metre, flat shading, unit normal) is tabulated once, so that a frame costs
    one ``cast_rays``, one table gather and the trilinear texture lookups.

    Args:
        scene: the scene.
        textures: one texture per scene texture index.
        intrinsics: ``(4,)`` ``fx fy cx cy``.
        size_wh: ``(W, H)``.
        uv_rng: random generator for the per-object texture offsets.
    """

    def __init__(self, scene: Scene, textures: list[np.ndarray], intrinsics: np.ndarray,
                 size_wh: tuple[int, int], uv_rng: np.random.Generator | None = None) -> None:
        self.scene = scene
        self.atlas = TextureAtlas(textures)
        self.K = np.asarray(intrinsics, np.float64)
        self.W, self.H = size_wh
        verts, faces, owner = scene.mesh()
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        fx, fy, cx, cy = self.K
        u, v = np.meshgrid(np.arange(self.W, dtype=np.float64), np.arange(self.H, dtype=np.float64))
        dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
        self.dirs_cam = dirs.astype(np.float32)
        self._dx = np.ascontiguousarray(self.dirs_cam[:, 0])  # (P,) x / z of every pixel ray
        self._dy = np.ascontiguousarray(self.dirs_cam[:, 1])
        self.inv_dir_norm = (1.0 / np.linalg.norm(dirs, axis=1)).astype(np.float32)
        self._tables(verts, faces, owner, uv_rng or np.random.default_rng(0))
        # Open3D commits the scene lazily on the first query: do it here, before any threads
        self.rc.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)))

    def _tables(self, verts: np.ndarray, faces: np.ndarray, owner: np.ndarray, rng: np.random.Generator) -> None:
        objs = self.scene.objects
        T = self.atlas.size
        offsets = rng.uniform(0, T, (len(objs), 3, 2))
        tri = verts[faces]  # (F, 3, 3) world
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        R = np.stack([o.R_wo for o in objs])[owner]  # (F, 3, 3)
        t = np.stack([o.t_wo for o in objs])[owner]  # (F, 3)
        local = np.einsum("fji,fkj->fki", R, tri - t[:, None])  # (F, 3 vertices, 3) object coords
        axis = np.argmax(np.abs(np.einsum("fji,fj->fi", R, n)), axis=1)  # tri-planar axis per face
        ia = np.where(axis == 0, 1, 0)
        ib = np.where(axis == 2, 1, 2)
        k = T / np.array([o.tile_m for o in objs])[owner]  # texels per metre
        rows = np.arange(len(faces))
        uv = np.stack([local[rows, :, ia], local[rows, :, ib]], -1) * k[:, None, None]  # (F, 3, 2)
        uv += offsets[owner, axis][:, None, :]
        shade = AMBIENT + DIFFUSE * np.abs(n @ self.scene.light_dir)
        # table columns: uv0 (2), uv1 - uv0 (2), uv2 - uv0 (2), normal (3), texels/m / fx (1), shade (1)
        self.table = np.concatenate([uv[:, 0], uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0], n,
                                     (k / self.K[0])[:, None], shade[:, None]], 1).astype(np.float32)
        self.table_cols = [np.ascontiguousarray(col) for col in self.table.T]  # 11 x (F,)
        self.tri_tex = np.array([o.texture for o in objs], np.int32)[owner]

    def cast(self, T_wc: np.ndarray, nthreads: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Colour (before exposure / noise) and z-depth of one view.

        Args:
            T_wc: ``(4, 4)`` camera-to-world.
            nthreads: Open3D ray-casting threads (0: all cores; 1 when frames render in parallel).
        Returns:
            ``colour (H, W, 3)`` float32 BGR in ~[0, 1.05], ``depth (H, W)`` float32 metres.
        """
        R = T_wc[:3, :3].astype(np.float32)
        # world directions d = R [x, y, 1], one contiguous row per axis (a BLAS (P, 3) x (3, 3)
        # matmul is slower and erratic when frames render in threads)
        dw = np.empty((3, len(self._dx)), np.float32)
        for k in range(3):
            np.multiply(self._dx, R[k, 0], out=dw[k])
            dw[k] += self._dy * R[k, 1]
            dw[k] += R[k, 2]
        rays = np.empty((len(self._dx), 6), np.float32)
        rays[:, :3] = T_wc[:3, 3]
        rays[:, 3:] = dw.T
        res = self.rc.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
        t = res["t_hit"].numpy()
        pid = res["primitive_ids"].numpy()
        hit = pid != INVALID_ID
        tri = np.where(hit, pid, 0).astype(np.int64)
        t = np.where(hit, t, 0.0).astype(np.float32)
        b = res["primitive_uvs"].numpy()
        b1, b2 = np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1])
        c = [np.take(col, tri) for col in self.table_cols]  # per-pixel rows of the triangle table
        u = c[0] + b1 * c[2] + b2 * c[4]
        v = c[1] + b1 * c[3] + b2 * c[5]
        cos = np.abs(c[6] * dw[0] + c[7] * dw[1] + c[8] * dw[2]) * self.inv_dir_norm
        footprint = t * c[9] / np.maximum(cos, MIN_COS)
        shape = (self.H, self.W)
        albedo = self.atlas.sample(np.take(self.tri_tex, tri).reshape(shape), u.reshape(shape),
                                   v.reshape(shape), footprint.reshape(shape))
        shade = np.where(hit, c[10], 0.0).astype(np.float32).reshape(shape)
        return albedo * shade[..., None], t.reshape(shape)

    def min_distance(self, points: np.ndarray) -> np.ndarray:
        """``(M,)`` exact distance of ``(M, 3)`` points to the scene surface."""
        return self.rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _exposure(cfg: SynthConfig, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Smooth exposure gain per frame, ``1 + amp * (sum of sinusoids in [-1, 1])``."""
    f = rng.uniform(*EXPOSURE_FREQ, 3)
    phi = rng.uniform(0, 2 * np.pi, 3)
    a = rng.uniform(0.3, 1.0, 3)
    a /= a.sum()
    return 1.0 + cfg.exposure_variation * (a * np.sin(2 * np.pi * f * t[:, None] + phi)).sum(1)


def build(cfg: SynthConfig):
    """Scene, renderer and trajectory of ``cfg`` (no rendering): ``(scene, renderer, trajectory, rngs)``."""
    cfg.validate()
    r_scene, r_tex, r_traj, r_expo, r_uv = _sub_rngs(cfg.seed, 5)
    scene = build_scene(cfg.scene, r_scene, n_objects=cfg.n_objects)
    n_tex = max(o.texture for o in scene.objects) + 1
    textures = _make_textures(cfg, n_tex, r_tex)
    renderer = Renderer(scene, textures, cfg.intrinsics(), (cfg.width, cfg.height), uv_rng=r_uv)
    duration = max(cfg.frames - 1, 1) / cfg.fps
    traj = make_trajectory(cfg.trajectory, scene, duration, r_traj)
    return scene, renderer, traj, r_expo


def render_sequence(cfg: SynthConfig | None = None, progress: bool = False,
                    workers: int | None = None) -> SyntheticSequence:
    """Render a synthetic sequence.

    Args:
        cfg: :class:`SynthConfig` (defaults: 120 frames of a handheld room at 320x240).
        progress: show a tqdm progress bar.
        workers: frames rendered concurrently by threads (default: :data:`RENDER_THREADS`, at most
            the CPU count); the result does not depend on it.
    Returns:
        :class:`SyntheticSequence` (bit-identical for equal configs).

    Example:
        >>> seq = render_sequence(SynthConfig(frames=10, height=96, width=128, seed=3))
        >>> seq.images.shape, seq.depths.shape, seq.T_wc.shape
        ((10, 96, 128, 3), (10, 96, 128), (10, 4, 4))
    """
    cfg = cfg or SynthConfig()
    scene, renderer, traj, r_expo = build(cfg)
    ts = np.arange(cfg.frames, dtype=np.float64) / cfg.fps
    T_wc = traj(ts)
    dist = renderer.min_distance(T_wc[:, :3, 3])
    if dist.min() < CLEARANCE * 0.99:  # guaranteed by the layout; checked because tests rely on it
        raise RuntimeError(f"synthetic camera came {dist.min():.3f} m close to the scene (< {CLEARANCE} m)")
    gain = _exposure(cfg, ts, r_expo).astype(np.float32)
    images = np.empty((cfg.frames, cfg.height, cfg.width, 3), np.uint8)
    depths = np.empty((cfg.frames, cfg.height, cfg.width), np.float32)
    blur = int(cfg.motion_blur)

    workers = max(1, int(workers if workers is not None else min(RENDER_THREADS, os.cpu_count() or 1)))
    nthreads = 1 if workers > 1 else 0  # one core per frame in flight, else Open3D uses them all

    def frame(i: int) -> None:
        colour, depths[i] = renderer.cast(T_wc[i], nthreads)
        if blur > 1:
            offs = ((np.arange(blur) + 0.5) / blur - 0.5) * cfg.shutter / cfg.fps
            colour = np.mean([renderer.cast(P, nthreads)[0] for P in traj(ts[i] + offs)], axis=0)
        img = colour * np.float32(255.0 * gain[i])
        if cfg.noise_sigma > 0:  # per-frame generator: frames are independent (threads, determinism)
            noise_rng = np.random.default_rng([int(cfg.seed), NOISE_STREAM, i])
            img += noise_rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.noise_sigma)
        images[i] = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    bar = tqdm(total=cfg.frames, desc="synth", unit="frame", disable=not progress)
    if workers == 1:
        for i in range(cfg.frames):
            frame(i)
            bar.update()
    else:
        with ThreadPoolExecutor(workers) as pool:
            for _ in pool.map(frame, range(cfg.frames)):
                bar.update()
    bar.close()
    verts, faces, owner = scene.mesh()
    counts = [len(o.vertices) for o in scene.objects]
    obj_tex = np.array([o.texture for o in scene.objects])
    rgb = (np.clip(renderer.atlas.mean_colours[obj_tex][:, ::-1], 0, 1) * 255).round().astype(np.uint8)
    vcol = np.repeat(rgb, counts, axis=0)
    return SyntheticSequence(images=images, depths=depths, T_wc=T_wc, intrinsics=cfg.intrinsics(),
                             timestamps=ts, mesh_vertices=verts, mesh_faces=faces, mesh_vertex_colors=vcol,
                             face_object=owner, config=cfg)


# ----------------------------------------------------------------------------------------------
# writers
# ----------------------------------------------------------------------------------------------
def write_mesh(seq: SyntheticSequence, path: str | os.PathLike) -> None:
    """Write the scene mesh (world frame, vertex colours) as PLY, atomically."""
    import trimesh

    mesh = trimesh.Trimesh(seq.mesh_vertices, seq.mesh_faces, vertex_colors=seq.mesh_vertex_colors, process=False)
    with atomic_path(path) as tmp:
        mesh.export(tmp)


def _imwrite(path: Path, img: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise OSError(f"cannot write {path}")


# Every name a writer (or ``stvo-map synth``, which adds ``synth_config.json``) puts in its
# output folder. The writers replace the folder as a whole, so an existing folder is only
# replaced when it holds nothing else: a typo in --out must never delete the user's files.
SYNTH_OUTPUT_NAMES = frozenset({
    "image_left", "depth_left", "pose_left.txt", "times.txt", "calib.txt", "scene_mesh.ply",
    "groundtruth.txt", "synth_config.json", "video.mkv", "video.mp4", "video.avi",
})


def check_output_dir(out_dir: str | os.PathLike) -> Path:
    """Check that the writers may create ``out_dir``, or replace it as a whole.

    Call it before rendering to fail early; the writers call it again.

    Raises:
        InputError: ``out_dir`` is a file, or a folder holding files other than
            :data:`SYNTH_OUTPUT_NAMES`.
        OSError: its location cannot take a new folder (message names ``out_dir``).
    Returns:
        ``Path(out_dir)``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} exists and is not a folder")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in SYNTH_OUTPUT_NAMES)
        if foreign:
            more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
            raise InputError(f"output folder {out} holds files that are not synthetic outputs "
                             f"({', '.join(foreign[:3])}{more}); it would be replaced as a whole: "
                             f"choose a new or empty folder")
    try:  # fail with the user's path, not the temporary folder's, when the location is unwritable
        out.parent.mkdir(parents=True, exist_ok=True)
        os.rmdir(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".probe", dir=out.parent))
    except OSError as e:
        raise OSError(e.errno, f"cannot create output folder: {e.strerror}", str(out)) from None
    return out


def write_tartanair(seq: SyntheticSequence, out_dir: str | os.PathLike, progress: bool = False) -> Path:
    """Write ``seq`` in TartanAir layout.

    Files: ``image_left/NNNNNN_left.png``, ``depth_left/NNNNNN_left_depth.npy`` (float32 m),
    ``pose_left.txt`` (``tx ty tz qx qy qz qw`` camera-to-world in NED, TartanAir's convention),
    plus ``calib.txt`` (DROID format), ``times.txt`` and ``scene_mesh.ply`` (OpenCV world frame,
    i.e. the frame :class:`~stvo.data.tartanair.TartanAirSource` returns poses in).

    The folder is written next to ``out_dir`` and swapped in as a whole (no stale files from an
    earlier, longer sequence). An existing ``out_dir`` must hold only synthetic outputs
    (:data:`SYNTH_OUTPUT_NAMES`), else :class:`~stvo.errors.InputError`.

    Returns:
        the output folder.
    """
    from stvo.data.trajectory_io import _fmt
    from stvo.data.poses import matrix_to_quat
    from stvo.data.tartanair import opencv_to_ned
    from stvo.utils.atomic import write_text_atomic

    out = check_output_dir(out_dir)
    with atomic_dir(out) as d:
        (d / "image_left").mkdir()
        (d / "depth_left").mkdir()
        for i in tqdm(range(len(seq)), desc="write", unit="frame", disable=not progress):
            _imwrite(d / "image_left" / f"{i:06d}_left.png", seq.images[i])
            np.save(d / "depth_left" / f"{i:06d}_left_depth.npy", seq.depths[i].astype(np.float32))
        t, q = matrix_to_quat(opencv_to_ned(seq.T_wc))
        write_text_atomic(d / "pose_left.txt", "".join(" ".join(_fmt(x) for x in (*t[i], *q[i])) + "\n" for i in range(len(t))))
        write_text_atomic(d / "times.txt", "".join(_fmt(x) + "\n" for x in seq.timestamps))
        write_calib(d / "calib.txt", seq.intrinsics)
        write_mesh(seq, d / "scene_mesh.ply")
    return out


VIDEO_CODECS = {  # codec name -> (fourcc, file name); FFV1 is lossless (docs/library_notes.md)
    "ffv1": ("FFV1", "video.mkv"),
    "mp4v": ("mp4v", "video.mp4"),
    "mjpg": ("MJPG", "video.avi"),
}


def write_video(seq: SyntheticSequence, out_dir: str | os.PathLike, codec: str = "ffv1", progress: bool = False) -> Path:
    """Write ``seq`` as a video + ``calib.txt`` + TUM ``groundtruth.txt`` (+ ``scene_mesh.ply``).

    The folder is written next to ``out_dir`` and swapped in as a whole, as in
    :func:`write_tartanair` (same rule for an existing ``out_dir``).

    Args:
        codec: ``"ffv1"`` (lossless .mkv), ``"mp4v"`` (.mp4) or ``"mjpg"`` (.avi).
    Returns:
        the path of the video file.
    """
    from stvo.data.trajectory_io import write_tum

    if codec not in VIDEO_CODECS:
        raise InputError(f"unknown codec {codec!r}; choose one of {', '.join(VIDEO_CODECS)}")
    out = check_output_dir(out_dir)
    fourcc, name = VIDEO_CODECS[codec]
    h, w = seq.images.shape[1:3]
    path = out / name
    with atomic_dir(out) as d:
        vw = cv2.VideoWriter(str(d / name), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*fourcc), float(seq.config.fps), (w, h))
        if not vw.isOpened():
            raise OSError(f"cannot open a {codec} video writer for {path}")
        try:
            for img in tqdm(seq.images, desc="video", unit="frame", disable=not progress):
                vw.write(np.ascontiguousarray(img))
        finally:
            vw.release()
        write_calib(d / "calib.txt", seq.intrinsics)
        write_tum(d / "groundtruth.txt", seq.timestamps, seq.T_wc)
        write_mesh(seq, d / "scene_mesh.ply")
    return path


def config_dict(cfg: SynthConfig) -> dict:
    """``cfg`` as a JSON-serialisable dict."""
    return asdict(cfg)
