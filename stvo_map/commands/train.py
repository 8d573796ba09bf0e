"""``stvo-map train``: train the STVO network (DROID-VO base, + TPM, + SAM) from a YAML config.

Data: TartanAir-layout folders with ground-truth depth and poses (``data.roots``) and/or synthetic
scenes rendered into ``data.cache_dir`` (``data.synthetic_scenes``). Outputs in ``run.out``:
resumable ``checkpoints/last.pt``, weights-only ``checkpoints/weights.pth`` / ``best.pth``,
``train_log.csv``, ``val_log.csv``, ``summary.json``. Re-running the same command resumes.
Ctrl-C or SIGTERM stops at the next training step and saves a resumable checkpoint (exit 130 /
143, stvo.utils.interrupt); a damaged ``last.pt`` or checkpoint is one line, exit 2.

Several processes or GPUs: ``torchrun --nproc_per_node=N -m stvo_map.cli train --config FILE``
(DDP; gloo on CPU, nccl on CUDA).

Presets: ``configs/train/cpu.yaml`` (the recipe used on a 2-core CPU), ``configs/train/paper.yaml``
(DROID's recipe at 384x512, 15 iterations, 7-frame clips, 250k steps).
"""
from __future__ import annotations

import argparse
import sys

EPILOG = """examples:
  stvo-map train --config configs/train/cpu.yaml --out outputs/train --max-steps 20
  stvo-map train --config configs/train/cpu.yaml
  stvo-map train --config configs/train/paper.yaml --device cuda
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train the STVO network from a YAML config (resumable, DDP through torchrun)",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", required=True, help="YAML training config (see configs/train/)")
    p.add_argument("--out", default=None, help="output folder (overrides run.out)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop this process after N steps (the schedule still spans optim.steps)")
    p.add_argument("--device", default=None, help="auto, cpu, cuda, cuda:N (overrides run.device)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per process (overrides run.threads)")
    p.add_argument("--no-resume", action="store_true", help="start over even if a resumable state exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from stvo.train.config import load_config
    from stvo.train.trainer import Trainer

    cfg = load_config(args.config)
    if args.out:
        cfg.run.out = args.out
    if args.max_steps is not None:
        cfg.run.max_steps = args.max_steps
    if args.device:
        cfg.run.device = args.device
    if args.threads:
        cfg.run.threads = args.threads
    if args.no_resume:
        cfg.run.resume = False
    if args.quiet:
        cfg.run.progress = False
    from stvo.utils.interrupt import StopRequested

    try:
        summary = Trainer(cfg).run()
    except StopRequested as e:
        print(f"stvo-map train: {e}: resumable state saved in {cfg.run.out} (the same command resumes)", file=sys.stderr)
        return e.exit_code
    if summary.get("val"):
        v = summary["val"]
        print(f"step {summary['step']}: validation flow EPE {v['flow_epe']:.3f} px, ATE {v['ate']:.4f}")
    print(f"outputs: {cfg.run.out}")
    return 0
