"""Per-dataset evaluation protocols of the paper (DROID-VO's, which STVO follows) and sequence discovery.

Each benchmark is read in its own folder layout (the readers of :mod:`stvo.data`) and run with the
settings DROID-SLAM's evaluation scripts use (``docs/benchmarks.md`` lists them with their origin):

=========  ==================================  =========  ========  ======  ======================
dataset    layout under ROOT                   resize     stride    preset  paper's sequences
=========  ==================================  =========  ========  ======  ======================
tum        ``rgbd_dataset_freiburg1_<name>/``   320x240    2         tum     360 desk desk2 floor
                                                                            plant room rpy teddy xyz
euroc      ``<V1_01_easy>/mav0/...``            512x320    1         euroc   V101 .. V203
eth3d      ``<cables_1>/rgb.txt ...``           area       1         eth3d   cables .. sfm_lab_room
                                               384*512
kitti      ``sequences/NN/`` + ``poses/NN.txt`` area       3         kitti   00 03 04 .. 10
                                               384*512
tartanair  ``<...>/P000/image_left/`` (any      native     1         default every trajectory found
           depth under ROOT)
=========  ==================================  =========  ========  ======  ======================

All are monocular: the ATE is Sim(3)-aligned (scale corrected), as in the paper. Images are
undistorted by the readers when the camera has distortion (TUM fr1/fr2, EuRoC).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from stvo.errors import InputError

# DROID-SLAM's evaluation resolution for ETH3D / KITTI and its demo: a target area of 384 x 512
# pixels, aspect kept (DROID demo.py / test_eth3d.py: h1 = h0 sqrt(384*512 / (h0 w0))).
DROID_AREA = 384 * 512
# Fraction of the frames that must be posed (associated with ground truth) for a sequence to count;
# below it the sequence is "failed" and printed "-" as in the paper (the benchmark's requirement: "under 90% posed").
MIN_POSED_FRACTION = 0.9
# Runs per sequence averaged: the paper reports the average of five runs (STVO paper, Sec. 4.2, for
# DPVO and itself).
PAPER_RUNS = 5


@dataclass(frozen=True)
class Protocol:
    """How one benchmark is run and scored.

    Attributes:
        dataset: name (``tum``, ``euroc``, ``eth3d``, ``kitti``, ``tartanair``).
        resize: ``(W, H)``, a pixel area, or ``None`` (native size).
        stride: input frame stride.
        preset: VO preset name (:mod:`stvo.vo.config`).
        sequences: the paper's sequences, as ``(column label, folder name)``.
        kitti_metrics: also report KITTI's translation / rotation drift.
        scale_known: the estimate is metric (SE(3) alignment) rather than monocular (Sim(3)).
        origin: where the settings come from.
    """

    dataset: str
    resize: tuple[int, int] | int | None
    stride: int
    preset: str
    sequences: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    kitti_metrics: bool = False
    scale_known: bool = False
    origin: str = ""


_TUM = ("360", "desk", "desk2", "floor", "plant", "room", "rpy", "teddy", "xyz")
_EUROC = (("V101", "V1_01_easy"), ("V102", "V1_02_medium"), ("V103", "V1_03_difficult"),
          ("V201", "V2_01_easy"), ("V202", "V2_02_medium"), ("V203", "V2_03_difficult"))
_ETH3D = ("cables", "camera_shake", "ceiling", "desk_changing", "einstein", "mannequin", "plant_scene",
          "sfm_lab_room")
_KITTI = ("00", "03", "04", "05", "06", "07", "08", "09", "10")

PROTOCOLS: dict[str, Protocol] = {
    "tum": Protocol("tum", (320, 240), 2, "tum", tuple((s, f"rgbd_dataset_freiburg1_{s}") for s in _TUM),
                    origin="DROID-SLAM test_tum.py: 640x480 -> 320x240, frames [::2], undistorted; paper Table 1"),
    "euroc": Protocol("euroc", (512, 320), 1, "euroc", _EUROC,
                      origin="DROID-SLAM test_euroc.py: image_size [320, 512] (H, W), undistorted; paper Table 2"),
    "eth3d": Protocol("eth3d", DROID_AREA, 1, "eth3d", tuple((s, f"{s}_1") for s in _ETH3D),
                      origin="DROID-SLAM test_eth3d.py: area 384*512; paper Table 3 (SLAM benchmark *_1)"),
    "kitti": Protocol("kitti", DROID_AREA, 3, "kitti", tuple((s, s) for s in _KITTI), kitti_metrics=True,
                      origin="DROID-VO on KITTI: stride 3 (DPVO reports stride 2), area 384*512; paper Table 4"),
    "tartanair": Protocol("tartanair", None, 1, "default", (),
                          origin="not in the paper's tables (TartanAir is its training set): native size, DROID demo preset"),
}
DATASETS = tuple(PROTOCOLS)


@dataclass
class Sequence:
    """One sequence of a benchmark: its column label and folder (``None`` when missing)."""

    label: str
    path: Path | None
    reason: str | None = None  # why it is missing


def _tartanair_trajectories(root: Path, max_depth: int = 4) -> list[Path]:
    found = []
    frontier = [root]
    for _ in range(max_depth):
        nxt = []
        for d in frontier:
            if (d / "image_left").is_dir():
                found.append(d)
                continue
            nxt += sorted(c for c in d.iterdir() if c.is_dir() and not c.name.startswith("."))
        frontier = nxt
    return sorted(found)


def _label_for(root: Path, path: Path) -> str:
    rel = path.relative_to(root)
    return "/".join(rel.parts) if rel.parts else path.name


def find_sequences(dataset: str, root: str | Path, names: list[str] | None = None) -> list[Sequence]:
    """The sequences to run: the paper's (or ``names``), each found in ``root`` or marked missing.

    Args:
        dataset: one of :data:`DATASETS`.
        root: the benchmark's root folder (its own layout, see the module docstring).
        names: column labels or folder names to run instead of the paper's list.
    Returns:
        :class:`Sequence` s in order; a missing one has ``path=None`` and a ``reason``.
    Raises:
        InputError: unknown dataset, or ``root`` is not a folder.
    """
    if dataset not in PROTOCOLS:
        raise InputError(f"unknown dataset '{dataset}' (choose from {', '.join(DATASETS)})")
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"benchmark root not found or not a folder: {root}")
    proto = PROTOCOLS[dataset]
    if dataset == "tartanair":
        trajs = _tartanair_trajectories(root)
        by_label = {_label_for(root, p): p for p in trajs}
        if names is None:
            if not trajs:
                raise InputError(f"no TartanAir trajectory (a folder with image_left/) under {root}")
            return [Sequence(k, v) for k, v in by_label.items()]
        out = []
        for n in names:
            hit = by_label.get(n) or next((p for k, p in by_label.items() if k.split("/")[-1] == n), None)
            out.append(Sequence(n, hit, None if hit else f"no trajectory '{n}' with image_left/ under {root}"))
        return out
    known = dict(proto.sequences)
    wanted = [(n, known.get(n, n)) for n in names] if names else list(proto.sequences)
    out = []
    for label, folder in wanted:
        if dataset == "kitti":
            p = root / "sequences" / folder
            gt = root / "poses" / f"{folder}.txt"
            if not p.is_dir():
                out.append(Sequence(label, None, f"{p} not found"))
            elif not gt.is_file():
                out.append(Sequence(label, None, f"ground truth {gt} not found"))
            else:
                out.append(Sequence(label, p))
            continue
        p = root / folder
        if not p.is_dir() and (root / label).is_dir():
            p = root / label
        out.append(Sequence(label, p) if p.is_dir() else Sequence(label, None, f"{root / folder} not found"))
    return out
