#!/usr/bin/env python
"""Cost of Depth Anything V2 inference (ViT-S by default) at several input sizes.

Times :meth:`stvo.net.depth_anything.DepthAnything.infer` (preprocessing + network + resize back)
on a 240x320 image (TartanAir-sized) for input sizes 518 (the official default), 392 and 266, with
randomly initialised weights (the cost does not depend on the weight values). Sizes are
interleaved and the best of ``--repeats`` runs is kept (robust to other load on a shared CPU); the
table gives seconds per image, the ratio to 518 measured in the same process, the network input
size, and the peak resident memory increase of one call (CPU) or ``max_memory_allocated`` (CUDA).

Usage:
    .venv/bin/python scripts/bench_dav2.py                       # CPU, 1 thread, outputs/bench_dav2.json
    .venv/bin/python scripts/bench_dav2.py --threads 4 --sizes 518,392,266,196
    .venv/bin/python scripts/bench_dav2.py --device cuda --batch 4
"""
from __future__ import annotations

import argparse
import json
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.net.depth_anything import DepthAnything, DepthAnythingConfig, DepthAnythingV2, input_shape  # noqa: E402
from stvo.utils.atomic import write_text_atomic  # noqa: E402
from stvo.utils.device import pick_device  # noqa: E402

IMAGE_HW = (240, 320)  # TartanAir P000_320x240 / the project's test size
SEED = 0


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return int(re.search(field + r":\s+(\d+)", f.read()).group(1))


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset VmHWM to the current RSS
    except OSError:
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", default="vits", choices=["vits", "vitb", "vitl"])
    ap.add_argument("--sizes", default="518,392,266", help="input sizes (shorter side), comma separated")
    ap.add_argument("--batch", type=int, default=1, help="images per call")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: shared machine)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="outputs/bench_dav2.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev = pick_device(args.device)
    torch.manual_seed(SEED)
    model = DepthAnythingV2(args.encoder)
    sizes = [int(s) for s in args.sizes.split(",")]
    rng = np.random.default_rng(SEED)
    images = rng.integers(0, 256, (args.batch, *IMAGE_HW, 3), dtype=np.uint8)
    est = DepthAnything(model, dev, DepthAnythingConfig(args.encoder, sizes[0], args.batch))
    est.config.input_size = min(sizes)
    est.infer(images[:1])  # warm-up (allocator, kernels)
    best = {s: float("inf") for s in sizes}
    peak = {s: 0.0 for s in sizes}
    for _ in range(args.repeats):
        for s in sizes:
            est.config.input_size = s
            if dev.type == "cuda":
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
            else:
                _reset_peak()
                base = _rss_kb("VmRSS") * 1024
            t = time.perf_counter()
            est.infer(images)
            if dev.type == "cuda":
                torch.cuda.synchronize()
                mem = torch.cuda.max_memory_allocated() - base
            else:
                mem = _rss_kb("VmHWM") * 1024 - base
            best[s] = min(best[s], (time.perf_counter() - t) / args.batch)
            peak[s] = max(peak[s], mem / 2**20)
    rows = []
    ref = best.get(518)
    print(f"Depth Anything V2 {args.encoder}, image {IMAGE_HW[0]}x{IMAGE_HW[1]}, device {dev}, "
          f"{args.threads} thread(s), batch {args.batch}, best of {args.repeats}")
    print(f"{'input':>6} {'net input':>10} {'s/image':>9} {'vs 518':>7} {'peak MB':>8}")
    for s in sizes:
        h, w = input_shape(IMAGE_HW, s)
        ratio = best[s] / ref if ref else None
        rows.append({"input_size": s, "net_input_hw": [h, w], "seconds_per_image": best[s], "ratio_vs_518": ratio,
                     "peak_memory_mb": peak[s]})
        print(f"{s:>6} {f'{h}x{w}':>10} {best[s]:>9.3f} {('%.2f' % ratio) if ratio else '-':>7} {peak[s]:>8.0f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    info = {"encoder": args.encoder, "image_hw": list(IMAGE_HW), "device": str(dev), "threads": args.threads,
            "batch": args.batch, "repeats": args.repeats, "torch": torch.__version__, "machine": platform.machine(),
            "processor": platform.processor(), "rows": rows}
    write_text_atomic(out, json.dumps(info, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
