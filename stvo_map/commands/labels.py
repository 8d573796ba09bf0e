"""``stvo-map labels INPUT --out DIR``: depth labels of a posed sequence for training, by multi-view stereo.

Every frame (or every --stride N-th) of INPUT's frames [--start, --end) is swept against its
neighbours by the project's multi-view stereo (the ``fuse --depth mvs`` stage) at the training's
storage size (the size stvo.train.real_scenes stores a sequence at for the --crop training crop),
and its depth is kept only where the multi-view geometric consistency filter passes (two source
views confirm it within 1 px and 1 %); elsewhere the label is 0. Nothing is interpolated.

Poses (--poses): ``gt`` the dataset's ground truth (KITTI, TartanAir, TUM / 7-Scenes); ``colmap``
COLMAP's incremental mapper on the frames (one SIMPLE_PINHOLE camera, its focal length refined;
its scale: the labels' depth is in COLMAP's units). An image folder without calibration starts
COLMAP from a guessed focal length (--intrinsics to give one).

Writes DIR atomically (replacing it as a whole): labels.json (pose source, MVS settings, frames
labelled, the kept fraction of each; against the dataset's depth where it has one, TartanAir's
rendered depth or a TUM-layout depth camera re-sampled into the colour camera of --intrinsics: the
median relative error), depth/NNNNNN.npy (float32, 0 = no label), poses_T_wc_tum.txt
(TUM, qx qy qz qw), intrinsics.txt (fx fy cx cy at the label size), images.txt (the source images).
A training config names DIR in ``data.real``: ``depth_labels: DIR`` on a ``kind: kitti`` entry, or
an entry ``{kind: labels, path: DIR}`` (docs/training.md).
"""
from __future__ import annotations

import argparse
import sys

from stvo.errors import InputError

EPILOG = """examples:
  stvo-map labels outputs/tartan/P000 --out outputs/labels/p000
  stvo-map labels datasets/kitti/sequences/07 --end 160 --out outputs/labels/kitti_07
  stvo-map labels captures/iphone_box/images --poses colmap --out outputs/labels/iphone
  stvo-map labels datasets/7scenes/seq_0000_0399 --end 240 --intrinsics 525,525,320,240 --out outputs/labels/7scenes
"""


def _hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--crop must be HxW (e.g. 120x160), got {text!r}") from None
    return h, w


def add_parser(sub) -> None:
    p = sub.add_parser("labels", help="depth labels of a posed sequence for training (multi-view stereo, consistency-filtered)",
                       description=__doc__, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="INPUT", help="a dataset sequence or image folder (what 'stvo-map run' reads)")
    p.add_argument("--out", metavar="DIR", required=True, help="the label folder to write")
    p.add_argument("--poses", choices=("gt", "colmap"), default="gt",
                   help="gt: the dataset's ground truth (default); colmap: COLMAP's incremental mapper")
    p.add_argument("--start", type=int, default=0, metavar="N", help="first frame (default 0)")
    p.add_argument("--end", type=int, default=None, metavar="N", help="one past the last frame (default: all)")
    p.add_argument("--stride", type=int, default=1, metavar="N", help="label every N-th frame (default 1)")
    p.add_argument("--crop", default="120x160", metavar="HxW",
                   help="the training crop the labels are for (sets the storage size; default 120x160)")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--calib", metavar="FILE", help="calibration file 'fx fy cx cy' of the raw images")
    cam.add_argument("--intrinsics", metavar="fx,fy,cx,cy", help="pinhole intrinsics of the raw images")
    p.add_argument("--no-check", action="store_true", help="do not compare with the dataset's depth")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stvo_map.commands.args import parse_intrinsics
    from stvo_map.labels import LabelOptions, make_labels

    if args.start < 0 or (args.end is not None and args.end <= args.start):
        raise InputError(f"--start / --end must give 0 <= start < end, got {args.start} / {args.end}")
    intr = parse_intrinsics(args.intrinsics)
    if intr is not None and len(intr) != 4:
        raise InputError("--intrinsics: labels need an undistorted pinhole camera fx,fy,cx,cy")
    opts = LabelOptions(pose_source=args.poses, start=args.start, end=args.end, crop_hw=_hw(args.crop),
                        stride=args.stride, intrinsics=intr, calib=args.calib, check=not args.no_check,
                        progress=not args.quiet)
    rec = make_labels(args.input, args.out, opts)
    msg = (f"stvo-map labels: {len(rec['labelled'])} frames labelled ({rec['pose_source']} poses), "
           f"{100 * rec['kept_fraction_mean']:.1f}% of pixels kept")
    chk = rec.get("check")
    if chk and chk.get("median_rel_error") is not None:
        msg += (f"; against the dataset's depth: median relative error {100 * chk['median_rel_error']:.2f}%, "
                f"{100 * chk['wrong_fraction']:.2f}% off by more than 10%")
    print(f"{msg} -> {args.out}", file=sys.stderr)
    return 0
