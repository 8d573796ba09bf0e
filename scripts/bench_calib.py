#!/usr/bin/env python
"""``--calib auto`` on the shared sequences: intrinsics error, and the VO's ATE with estimated vs true intrinsics.

For each sequence: ``stvo-map run --calib auto`` and ``stvo-map run`` with the dataset's own
calibration, same frames and options (``--matcher dis``); reported: the self-calibrated focal
length and principal point against the true ones (relative to the true focal / the image size),
confidence, COLMAP seconds, and both runs' Sim(3) ATE (ratio estimated / true).

* KITTI 07, frames 0-159 at half resolution (``--resize 613x185``), stride 1;
* TartanAir P000 (320x240), 100 frames;
* the synthetic generator's video (room scene, handheld trajectory, 256x192, f = 180 px, 48
  frames; written to the work folder without its calib.txt being used by the auto run).

Usage:
    .venv/bin/python scripts/bench_calib.py                      # table + outputs/bench_calib.json
    .venv/bin/python scripts/bench_calib.py --only tartanair --max-frames 60
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stvo.data import open_input  # noqa: E402
from stvo.io.run_dir import RunDir  # noqa: E402
from stvo.utils.atomic import write_json_atomic  # noqa: E402
from stvo_map.cli import main as cli_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("STVO_SHARED_DATA", REPO.parent / "shared" / "data"))
SEQUENCES = {
    "kitti07": (SHARED / "kitti" / "sequences" / "07", ["--resize", "613x185"]),
    "tartanair": (SHARED / "tartanair" / "P000_320x240", []),
    "synthetic": (None, []),  # rendered on the fly (synthetic_video)
}
SYNTH_SIZE, SYNTH_F, SYNTH_FRAMES = (256, 192), 180.0, 48  # as tests/stvo_map/test_calib_auto.py


def synthetic_video(work: Path) -> Path:
    """The synthetic generator's video with its ground truth (``--gt``) and true ``calib.txt``."""
    from stvo.data.synthetic import SynthConfig, render_sequence, write_video

    d = work / "synthetic_video"
    if not (d / "video.mkv").is_file():
        seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=SYNTH_FRAMES,
                                          width=SYNTH_SIZE[0], height=SYNTH_SIZE[1], fx=SYNTH_F, fy=SYNTH_F, seed=3))
        return write_video(seq, d, codec="ffv1")
    return d / "video.mkv"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", choices=sorted(SEQUENCES), action="append", help="run only these sequences")
    ap.add_argument("--max-frames", type=int, help="frames per sequence (default: all)")
    ap.add_argument("--work", default=str(REPO / "outputs" / "bench_calib_runs"), help="run folders")
    ap.add_argument("--out", default=str(REPO / "outputs" / "bench_calib.json"))
    args = ap.parse_args()
    rows = []
    for name in args.only or sorted(SEQUENCES):
        path, extra = SEQUENCES[name]
        if path is None:
            path = synthetic_video(Path(args.work))
            extra = ["--gt", str(path.parent / "groundtruth.txt")]
        if not path.exists():
            print(f"{name}: {path} not found, skipped", file=sys.stderr)
            continue
        opts = ["--matcher", "dis", "--device", "cpu", "--quiet", *extra]
        if args.max_frames:
            opts += ["--max-frames", str(args.max_frames)]
        row = {"sequence": name}
        for mode in ("true", "auto"):
            out = Path(args.work) / name / mode
            t = time.perf_counter()
            rc = cli_main(["run", str(path), "--out", str(out), *opts, *(["--calib", "auto"] if mode == "auto" else [])])
            row[f"{mode}_seconds"] = time.perf_counter() - t
            row[f"{mode}_rc"] = rc
            if rc != 0:
                continue
            info = RunDir(out).read_info()
            row[f"{mode}_ate"] = info.get("ate", {}).get("rmse")
            if mode == "auto":
                ca = info["calib_auto"]
                # the dataset's own calibration (the synthetic video's calib.txt next to it)
                src = open_input(path)
                K = src.native_intrinsics
                W, H = src.native_size
                est = ca["native_intrinsics"]
                row.update(confidence=ca["confidence"], colmap_seconds=ca["seconds"],
                           registered=f"{ca['registered']}/{ca['frames']}",
                           focal_true=float(K[0]), focal_est=float(est[0]),
                           focal_err_pct=100 * abs(est[0] - K[0]) / K[0],
                           pp_err_pct_of_size=100 * max(abs(est[2] - K[2]) / W, abs(est[3] - K[3]) / H))
        if row.get("true_ate") and row.get("auto_ate"):
            row["ate_ratio"] = row["auto_ate"] / row["true_ate"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    cols = ["sequence", "focal_true", "focal_est", "focal_err_pct", "pp_err_pct_of_size", "confidence", "registered",
            "true_ate", "auto_ate", "ate_ratio", "colmap_seconds"]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r.get(c):.4g}" if isinstance(r.get(c), float) else str(r.get(c)) for c in cols))
    write_json_atomic(args.out, {"rows": rows, "note": "wall seconds on a shared, loaded 2-core machine"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
