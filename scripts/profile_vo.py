"""Where the VO's time goes: cProfile of ``VisualOdometry`` with the ``dis`` matcher.

Sequences: KITTI 07 (``--kitti-frames`` frames, 616x184, preset kitti) and the synthetic handheld
room video at 240x320 (``--synth-frames`` frames; the issue's long run has 2000). Prints, per
sequence, the VO's seconds per stage and the functions with the largest own and cumulative time
(cProfile with a CPU-time clock, so that other processes' load does not distort it), and writes
them as JSON (``--json``, default ``outputs/profile_vo.json``). One thread
(``torch.set_num_threads(1)``) unless ``--threads``; ``--preset`` picks the VO preset.

Usage: ``python scripts/profile_vo.py [--kitti-frames 100] [--synth-frames 400] [--set KEY=VALUE ...]``
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
TOP = 25  # functions listed per ordering


def _frames(name: str, data: Path, n: int, tmp: Path):
    from stvo.data import open_input

    if name == "kitti07":
        return open_input(str(data / "kitti" / "sequences" / "07"), resize=(616, 184), end=n), "kitti"
    from stvo.data.synthetic import SynthConfig, render_sequence, write_video

    seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=n, height=240, width=320, seed=0))
    path = write_video(seq, tmp, codec="ffv1")
    return open_input(str(path)), "default"


def profile_one(name: str, data: Path, n: int, overrides: list[str], tmp: Path, preset: str | None = None) -> dict:
    import torch

    from stvo.vo.config import load_preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.dense.odometry import VisualOdometry

    src, preset_name = _frames(name, data, n, tmp)
    cfg = load_preset(preset or preset_name, overrides)
    torch.manual_seed(cfg.seed)
    vo = VisualOdometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=src.intrinsics)
    frames = list(src)
    prof = cProfile.Profile(time.process_time)  # CPU time: robust to other processes' load
    t, c = time.perf_counter(), time.process_time()
    prof.enable()
    for fr in frames:
        vo.track(fr)
    res = vo.finish()
    prof.disable()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    out = {"sequence": name, "frames": len(frames), "keyframes": len(res.keyframes), "seconds": wall,
           "cpu_seconds": cpu,
           "fps": len(frames) / wall, "stages": {k: round(v, 3) for k, v in res.stats["seconds"].items()},
           "frontend_updates": res.stats["frontend_updates"], "mean_ba_edges": res.stats.get("mean_ba_edges")}
    for order in ("tottime", "cumulative"):
        buf = io.StringIO()
        st = pstats.Stats(prof, stream=buf)
        st.sort_stats(order).print_stats(TOP)
        out[order] = buf.getvalue()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=os.environ.get("STVO_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    ap.add_argument("--kitti-frames", type=int, default=100)
    ap.add_argument("--synth-frames", type=int, default=400)
    ap.add_argument("--only", choices=["kitti07", "synthetic"])
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--preset", help="VO preset (default: kitti for KITTI, default for the synthetic video)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=str(REPO / "outputs" / "profile_vo.json"))
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    results = []
    with tempfile.TemporaryDirectory(prefix="stvo-profile-") as tmp:
        for name, n in (("kitti07", a.kitti_frames), ("synthetic", a.synth_frames)):
            if a.only and name != a.only:
                continue
            if name == "kitti07" and not (Path(a.data) / "kitti").is_dir():
                print("kitti07: skipped (no data)")
                continue
            r = profile_one(name, Path(a.data), n, a.set, Path(tmp), a.preset)
            results.append(r)
            print(f"== {name}: {r['frames']} frames, {r['keyframes']} keyframes, {r['seconds']:.1f} s wall, "
                  f"{r['cpu_seconds']:.1f} s CPU "
                  f"({r['fps']:.2f} frames/s), stages {r['stages']}, {r['frontend_updates']} updates, "
                  f"{r['mean_ba_edges']} BA edges per update")
            print(r["tottime"])
            print(r["cumulative"])
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
