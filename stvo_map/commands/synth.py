"""``stvo-map synth``: render a procedural RGB-D sequence with ground truth.

Writes TartanAir layout (``image_left/``, ``depth_left/``, ``pose_left.txt`` in NED, plus
``calib.txt``, ``times.txt``) or, with ``--video``, a video + ``calib.txt`` + TUM
``groundtruth.txt``; both with the scene mesh ``scene_mesh.ply`` and ``synth_config.json``.
Either output can be read back with ``stvo-map run`` / :func:`stvo.data.open_input`.
"""
from __future__ import annotations

import argparse
import json

from stvo.data.scenes import SCENES
from stvo.data.trajectories import TRAJECTORIES
from stvo.utils.atomic import write_text_atomic

EPILOG = """examples:
  stvo-map synth --out outputs/scene --frames 120 --video
  stvo-map synth --out outputs/tartan/P000 --frames 40
  stvo-map synth --out outputs/corridor --scene corridor --trajectory forward --frames 200 --video --codec mp4v
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="render a synthetic RGB-D sequence with ground truth (TartanAir layout or video)",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--scene", choices=SCENES, default="room")
    p.add_argument("--trajectory", choices=TRAJECTORIES, default="handheld")
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--video", action="store_true", help="write a video + calib.txt + groundtruth.txt")
    p.add_argument("--codec", choices=["ffv1", "mp4v", "mjpg"], default="ffv1",
                   help="video codec (ffv1: lossless .mkv)")
    p.add_argument("--textures", default=None, help="folder of images to sample textures from")
    p.add_argument("--motion-blur", type=int, default=0, help="renders averaged per frame (0 = off)")
    p.add_argument("--noise", type=float, default=1.0, help="sensor noise sigma in grey levels")
    p.add_argument("--exposure", type=float, default=0.05, help="relative exposure variation amplitude")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stvo.data.synthetic import (SynthConfig, check_output_dir, config_dict, render_sequence,
                                     write_tartanair, write_video)

    out = check_output_dir(args.out)  # fail before rendering, not after
    cfg = SynthConfig(scene=args.scene, trajectory=args.trajectory, frames=args.frames, height=args.height,
                      width=args.width, seed=args.seed, fps=args.fps, texture_dir=args.textures,
                      motion_blur=args.motion_blur, noise_sigma=args.noise, exposure_variation=args.exposure)
    cfg.validate()
    seq = render_sequence(cfg, progress=True)
    if args.video:
        target = write_video(seq, out, codec=args.codec, progress=True)
    else:
        target = write_tartanair(seq, out, progress=True)
    write_text_atomic(out / "synth_config.json", json.dumps(config_dict(cfg), indent=2) + "\n")
    print(f"wrote {len(seq)} frames {cfg.width}x{cfg.height} ({cfg.scene}, {cfg.trajectory}, seed {cfg.seed}) to {target}")
    return 0
