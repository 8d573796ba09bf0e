#!/usr/bin/env python
"""Draw the project's data flow, frame to mesh, as docs/images/architecture.png (matplotlib).

The boxes are the stages, coloured by the package that owns them (stvo, stvo_map, viewers); the
grey boxes are files of the run folder (names from stvo.io.run_dir). docs/architecture.md shows the
picture and describes each stage.

Usage (from the repository root):
    .venv/bin/python scripts/render_architecture.py                 # writes docs/images/architecture.png
    .venv/bin/python scripts/render_architecture.py --out /tmp/a.png
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch, Patch  # noqa: E402

from stvo.io import run_dir as rd  # noqa: E402
from stvo.utils.atomic import atomic_path  # noqa: E402

DEFAULT_OUT = REPO / "docs" / "images" / "architecture.png"
# Package colours (colour-blind-safe pairs of the Okabe-Ito palette) and the files' grey.
COLOURS = {"stvo": "#56B4E9", "stvo_map": "#E69F00", "viewers": "#009E73", "file": "#DDDDDD", "input": "#FFFFFF"}
FIG_SIZE_IN = (13.0, 7.4)
DPI = 110
BOX_W, BOX_H = 2.1, 0.95

# (key, x, y, package, title, detail): centre positions on a 14 x 8 canvas, rows top to bottom
NODES = [
    ("input", 1.4, 7.0, "input", "frames", "video, photo folder,\nTUM / EuRoC / ETH3D /\nKITTI / TartanAir, synth"),
    ("data", 4.1, 7.0, "stvo", "stvo.data", "readers, undistortion,\nresize to working size"),
    ("calib", 1.4, 5.3, "stvo_map", "self_calib", "run --calib auto:\nKLT tracks + COLMAP\nfocal estimate"),
    ("vo", 7.0, 7.0, "stvo", "stvo.vo", "motion filter, dense (DROID)\nor sparse (KLT + PnP) frontend,\nfiller, track refinement"),
    ("net", 7.0, 5.3, "stvo", "stvo.net / geom", "STVONet matcher or DIS,\nlie groups, dense /\npoint BA"),
    ("run", 10.0, 7.0, "file", "run folder", f"{rd.TRAJECTORY_FILE}\n{rd.KEYFRAMES_FILE}\n{rd.RUN_JSON}"),
    ("eval", 12.7, 7.0, "stvo", "stvo.eval", f"ATE / RPE / KITTI drift\n(evo) -> {rd.ATE_JSON}"),
    ("mvs", 10.0, 5.3, "stvo_map", "stvo_map.mvs", "plane-sweep depth per\nkeyframe, consistency,\nfill, uncertainty"),
    ("fusion", 10.0, 3.6, "stvo_map", "fusion", "consistency filter,\nTSDF (Open3D), marching\ncubes, point cloud"),
    ("export", 7.0, 3.6, "stvo_map", "exports", "PLY / GLB / OBJ,\nCOLMAP model,\nnerfstudio dataset"),
    ("map", 4.1, 3.6, "file", f"{rd.MAP_DIR}/", f"{rd.MESH_STEM}.ply, {rd.POINTS_FILE},\n{rd.CAMERAS_FILE}, {rd.DEPTHS_FILE},\n{rd.MAP_JSON}"),
    ("colmap", 12.7, 5.3, "stvo_map", "colmap-check", "COLMAP SfM on the same\nframes -> " + rd.COLMAP_CHECK_JSON),
    ("bench", 12.7, 3.6, "stvo_map", "stvo_map.bench", "per-dataset protocols,\nruns, tables against\nCOLMAP"),
    ("viewers", 4.1, 1.6, "viewers", "viewers", f"render (PNG) of the run\nfolder and map/, {rd.REPORT_FILE},\n{rd.VIDEO_FILE}, .rrd"),
    ("render", 1.4, 1.6, "file", f"{rd.RENDER_DIR}/", f"{rd.TRAJECTORY_PNG}, map.png,\n{rd.VIDEO_FILE}"),
]
# (from, to, label): the data that flows
EDGES = [
    ("input", "data", "frames"),
    ("data", "vo", "images,\nintrinsics"),
    ("input", "calib", ""),
    ("calib", "data", "fx fy cx cy"),
    ("net", "vo", "flow, weights"),
    ("vo", "run", "T_wc,\nkeyframes"),
    ("run", "eval", ""),
    ("run", "mvs", "keyframes"),
    ("mvs", "fusion", "depth, confidence,\ninv_sigma"),
    ("fusion", "export", "mesh,\npoints"),
    ("export", "map", ""),
    ("run", "colmap", ""),
    ("bench", "colmap", ""),
    ("map", "viewers", ""),
    ("viewers", "render", ""),
]


def draw(out: Path) -> Path:
    fig, ax = plt.subplots(figsize=FIG_SIZE_IN, dpi=DPI)
    ax.set_xlim(0, 14)
    ax.set_ylim(0.6, 7.9)
    ax.set_axis_off()
    centres = {}
    for key, x, y, pkg, title, detail in NODES:
        centres[key] = (x, y)
        style = "round,pad=0.05,rounding_size=0.12"
        ax.add_patch(FancyBboxPatch((x - BOX_W / 2, y - BOX_H / 2), BOX_W, BOX_H, boxstyle=style,
                                    facecolor=COLOURS[pkg], edgecolor="#333333", linewidth=1.0,
                                    linestyle="--" if pkg == "input" else "-"))
        ax.text(x, y + BOX_H / 2 - 0.17, title, ha="center", va="center", fontsize=9.5, weight="bold")
        ax.text(x, y - 0.1, detail, ha="center", va="center", fontsize=7.2, linespacing=1.15)
    for a, b, label in EDGES:
        (xa, ya), (xb, yb) = centres[a], centres[b]
        # leave and enter through the box borders (horizontal or vertical neighbours)
        dx, dy = xb - xa, yb - ya
        if abs(dx) * BOX_H >= abs(dy) * BOX_W:
            sx = BOX_W / 2 * (1 if dx > 0 else -1)
            start, end = (xa + sx, ya + dy * (sx / dx) if dx else ya), (xb - sx, yb - dy * (sx / dx) if dx else yb)
        else:
            sy = BOX_H / 2 * (1 if dy > 0 else -1)
            start, end = (xa + dx * (sy / dy), ya + sy), (xb - dx * (sy / dy), yb - sy)
        ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=13, linewidth=1.2,
                                     color="#333333", shrinkA=2, shrinkB=2))
        if label:
            mx, my = (start[0] + end[0]) / 2, (start[1] + end[1]) / 2
            ax.text(mx, my + 0.06, label, ha="center", va="bottom", fontsize=6.5, style="italic",
                    color="#222222", bbox=dict(facecolor="white", edgecolor="none", alpha=0.85, pad=0.6))
    ax.legend(handles=[Patch(facecolor=COLOURS["stvo"], edgecolor="#333333", label="stvo (VO library)"),
                       Patch(facecolor=COLOURS["stvo_map"], edgecolor="#333333", label="stvo_map (mapping, CLI)"),
                       Patch(facecolor=COLOURS["viewers"], edgecolor="#333333", label="viewers (rendering)"),
                       Patch(facecolor=COLOURS["file"], edgecolor="#333333", label="files (stvo.io.run_dir)")],
              loc="lower right", fontsize=8, frameon=False, ncol=2)
    ax.set_title("STVO-Map: from frames to a mesh (imports point down: viewers and stvo_map use stvo)",
                 fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        # no creation date or software version in the file, so that reruns give the same bytes
        fig.savefig(tmp, format="png", metadata={"Software": None})
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="example: .venv/bin/python scripts/render_architecture.py")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="PNG to write (default: %(default)s)")
    args = ap.parse_args(argv)
    print(draw(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
