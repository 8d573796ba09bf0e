#!/usr/bin/env python
"""Draw the project's data flow, frames to report, as docs/images/architecture.png (matplotlib).

The middle column is the pipeline's stages, top to bottom in the order of
``stvo_map.pipeline.STAGES`` (read from the module); on the left the library each stage runs, on
the right the run-folder files it writes (names from stvo.io.run_dir), coloured by the package
that owns them (stvo, stvo_map, viewers); brackets show which stages each command runs.
docs/architecture.md shows the picture and describes each stage.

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
from stvo_map import pipeline  # noqa: E402

STAGES = [f.__name__ for f in pipeline.STAGES]

DEFAULT_OUT = REPO / "docs" / "images" / "architecture.png"
# Package colours (colour-blind-safe pairs of the Okabe-Ito palette) and the files' grey.
COLOURS = {"stvo": "#56B4E9", "stvo_map": "#E69F00", "viewers": "#009E73", "file": "#DDDDDD", "input": "#FFFFFF"}
FIG_SIZE_IN = (13.0, 8.6)
DPI = 110
BOX_W, BOX_H = 2.7, 0.66  # a box; file boxes are FILE_W wide
FILE_W = 3.3
ROW_H = 0.82  # vertical distance of two stages
X_LIB, X_STAGE, X_FILE, X_CMD = 1.45, 4.6, 8.55, 11.0
TOP = 7.9

# the stages of stvo_map/pipeline.py, top to bottom in its order: (function, package, what it does)
STAGE_TEXT = {
    "frames": ("input", "INPUT: video, photo folder, TUM / EuRoC /\nETH3D / KITTI / TartanAir, synth"),
    "calibration": ("stvo_map", "the camera: calib file, dataset, EXIF,\n--calib auto (self-calibration)"),
    "odometry": ("stvo", "dense (DROID BA) or sparse (KLT, PnP,\npoint BA) frontend, pose of every frame"),
    "global_optimization": ("stvo", "loop closure, relocalization,\nSim(3) pose graph, global BA"),
    "keyframe_depth": ("stvo_map", "multi-view stereo per keyframe\n(plane sweep, consistency, fill)"),
    "fusion": ("stvo_map", "consistency filter, TSDF (Open3D),\nmarching cubes, point cloud"),
    "exports": ("stvo_map", "COLMAP model, nerfstudio dataset;\n" + rd.MAP_JSON),
    "checks": ("stvo_map", "COLMAP SfM on the same frames,\nATE of the VO against it"),
    "report": ("viewers", "map, trajectory against the ground\ntruth, depths, fly-through, " + rd.REPORT_FILE),
}
# the library each stage runs (left column): (package colour, module, detail)
LIBRARIES = {
    "frames": ("stvo", "stvo.data", "readers, undistortion,\nresize to working size"),
    "calibration": ("stvo_map", "stvo_map.calib", "KLT tracks + COLMAP\n(stvo_map.colmap)"),
    "odometry": ("stvo", "stvo.vo", "dense/, sparse/, matchers\n(stvo.net: STVONet or DIS)"),
    "global_optimization": ("stvo", "stvo.globalopt", "retrieval, PnP,\npose graph (gtsam)"),
    "keyframe_depth": ("stvo_map", "stvo_map.mvs", "views, sweep, planes,\nuncertainty"),
    "fusion": ("stvo_map", "stvo_map.fusion", "tsdf, map_size,\ndepth_prior"),
    "exports": ("stvo_map", "stvo_map.export", "mesh (PLY/GLB/OBJ),\ncolmap, nerfstudio"),
    "checks": ("stvo_map", "stvo_map.colmap", "driver (pycolmap), sfm,\ncheck; stvo.eval (evo)"),
    "report": ("viewers", "viewers", "run_render, map_render,\nreport, flythrough"),
}
# the files each stage writes into the run folder (right column; names from stvo.io.run_dir)
FILES = {
    "odometry": ("run folder", f"{rd.TRAJECTORY_VO_FILE}, {rd.KEYFRAMES_VO_FILE},\n"
                               f"{rd.RUN_JSON}, {rd.ATE_JSON}"),
    "global_optimization": ("run folder", f"{rd.TRAJECTORY_FILE}, {rd.KEYFRAMES_FILE},\n"
                                          f"{rd.RUN_JSON} (global_opt), {rd.ATE_JSON}"),
    "keyframe_depth": (f"{rd.MAP_DIR}/", f"{rd.DEPTHS_FILE}"),
    "fusion": (f"{rd.MAP_DIR}/", f"{rd.MESH_STEM}.ply/.glb/.obj, {rd.POINTS_FILE},\n{rd.CAMERAS_FILE}"),
    "exports": (f"{rd.MAP_DIR}/", f"{rd.COLMAP_DIR}/, {rd.NERFSTUDIO_DIR}/, {rd.MAP_JSON}"),
    "checks": ("run folder", f"{rd.COLMAP_CHECK_JSON}, {rd.COLMAP_SFM_DIR}/"),
    "report": (f"{rd.RENDER_DIR}/, {rd.REPORT_FILE}", f"{rd.TRAJECTORY_PNG}, map.png, {rd.DEPTH_PNG_PREFIX}*.png,\n"
                                                      f"{rd.VIDEO_FILE}, {rd.RENDER_JSON}"),
}
# the commands: (name, first stage, last stage); `all` runs every stage, in order
COMMANDS = [("run", "frames", "global_optimization"), ("fuse", "keyframe_depth", "exports"),
            ("colmap-check", "checks", "checks"), ("render", "report", "report")]


def _nodes():
    """(key, x, y, package, title, detail) of every box; (from, to, label) of every arrow."""
    nodes, edges = [], []
    for i, name in enumerate(STAGES):
        y = TOP - i * ROW_H
        pkg, what = STAGE_TEXT[name]
        nodes.append((name, X_STAGE, y, "input" if pkg == "input" else pkg, name.replace("_", " "), what))
        lpkg, module, detail = LIBRARIES[name]
        nodes.append(("lib_" + name, X_LIB, y, lpkg, module, detail))
        edges.append(("lib_" + name, name, ""))
        if i:
            edges.append((STAGES[i - 1], name, ""))
        if name in FILES:
            title, files = FILES[name]
            nodes.append(("file_" + name, X_FILE, y, "file", title, files))
            edges.append((name, "file_" + name, "writes"))
    return nodes, edges


NODES, EDGES = _nodes()


def _width(key: str) -> float:
    return FILE_W if key.startswith("file_") else BOX_W


def draw(out: Path) -> Path:
    fig, ax = plt.subplots(figsize=FIG_SIZE_IN, dpi=DPI)
    ax.set_xlim(0, 14)
    y_low = TOP - (len(STAGES) - 1) * ROW_H - 0.9
    ax.set_ylim(y_low, TOP + 0.75)
    ax.set_axis_off()
    centres = {}
    for key, x, y, pkg, title, detail in NODES:
        centres[key] = (x, y)
        w = _width(key)
        style = "round,pad=0.04,rounding_size=0.1"
        ax.add_patch(FancyBboxPatch((x - w / 2, y - BOX_H / 2), w, BOX_H, boxstyle=style,
                                    facecolor=COLOURS[pkg], edgecolor="#333333", linewidth=1.0,
                                    linestyle="--" if pkg == "input" else "-"))
        ax.text(x, y + BOX_H / 2 - 0.13, title, ha="center", va="center", fontsize=9.0, weight="bold")
        ax.text(x, y - 0.1, detail, ha="center", va="center", fontsize=7.0, linespacing=1.1)
    for a, b, label in EDGES:
        (xa, ya), (xb, yb) = centres[a], centres[b]
        if ya == yb:  # a row: library -> stage -> files
            sx = 1 if xb > xa else -1
            start, end = (xa + sx * _width(a) / 2, ya), (xb - sx * _width(b) / 2, yb)
        else:  # the stage chain, top to bottom
            start, end = (xa, ya - BOX_H / 2), (xb, yb + BOX_H / 2)
        ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=11, linewidth=1.1,
                                     color="#333333", shrinkA=1, shrinkB=1))
        if label:
            ax.text((start[0] + end[0]) / 2, ya + 0.03, label, ha="center", va="bottom", fontsize=6.5,
                    style="italic", color="#222222")
    # the commands: brackets over the stages each one runs
    for name, first, last in COMMANDS:
        y0, y1 = centres[first][1] + BOX_H / 2, centres[last][1] - BOX_H / 2
        ax.plot([X_CMD, X_CMD + 0.12, X_CMD + 0.12, X_CMD], [y0, y0, y1, y1], color="#333333", linewidth=1.1)
        ax.text(X_CMD + 0.25, (y0 + y1) / 2, f"stvo-map {name}", ha="left", va="center", fontsize=8.5)
    y0, y1 = centres[STAGES[0]][1] + BOX_H / 2, centres[STAGES[-1]][1] - BOX_H / 2
    xa = X_CMD + 2.1
    ax.plot([xa, xa + 0.12, xa + 0.12, xa], [y0, y0, y1, y1], color="#333333", linewidth=1.1)
    ax.text(xa + 0.22, (y0 + y1) / 2, "stvo-map\nall", ha="left", va="center", fontsize=8.5)
    ax.text(X_LIB, TOP + 0.55, "library (what the stage runs)", ha="center", fontsize=8.5, style="italic")
    ax.text(X_STAGE, TOP + 0.55, "stage (stvo_map/pipeline.py)", ha="center", fontsize=8.5, style="italic")
    ax.text(X_FILE, TOP + 0.55, "files it writes (stvo.io.run_dir)", ha="center", fontsize=8.5, style="italic")
    ax.legend(handles=[Patch(facecolor=COLOURS["stvo"], edgecolor="#333333", label="stvo (VO library)"),
                       Patch(facecolor=COLOURS["stvo_map"], edgecolor="#333333", label="stvo_map (mapping, CLI)"),
                       Patch(facecolor=COLOURS["viewers"], edgecolor="#333333", label="viewers (rendering)"),
                       Patch(facecolor=COLOURS["file"], edgecolor="#333333", label="files (stvo.io.run_dir)")],
              loc="lower left", bbox_to_anchor=(0.0, -0.02), fontsize=8, frameon=False, ncol=4)
    ax.set_title("STVO-Map: the pipeline's stages, frames to report (imports point down: viewers and "
                 "stvo_map use stvo)", fontsize=11)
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
