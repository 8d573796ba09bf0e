"""Benchmark of the visual odometry: frames/s and memory of both matchers, and bounded memory on a long run.

1. Speed: the synthetic handheld room sequence at 240x320 through the sparse frontend (row ``klt``,
   preset ``sparse``), the dense frontend with the ``dis`` matcher and with the ``stvo`` matcher
   (untrained weights: the DROID reference state dict when ../shared/reference is present, else a random network; every frame is made a keyframe because an
   untrained network never passes the motion filter, so this is the matcher's worst case). The
   ``stvo`` matcher runs twice: with each edge's correlation pyramid cached (DROID's frontend,
   the default) and, as the baseline in the same process, with the memory-light on-demand lookup
   (row ``stvo-od``).
2. Memory: a long synthetic video (2000 frames; --quick: 600) streamed from disk through the VO of
   ``--long-preset`` (default ``default``: dense, ``dis``; ``sparse``: the sparse frontend), with its
   frames/s overall and at steady state (after frame 500); resident memory in use (VmRSS after ``malloc_trim``, see :func:`in_use_rss_mb`; raw VmRSS is
   recorded too) at frame 500 (--quick: 150) and at the last frame, and a curve every 100 frames.
   The VO's buffers are bounded (window + spill to disk), so the two must agree within 10 %. This
   runs first, before the speed runs, whose freed memory would otherwise hide growth.

3. ``--vs-colmap``: the VO and COLMAP (pycolmap SfM, SIFT, sequential matching, fixed
   pinhole camera, largest model, 2 threads) on the same frames of every shared real sequence
   (KITTI 06 frames 0-50, KITTI 07 frames 0-159 at stride 1 and 2, all at 616x184; TartanAir
   P000, 100 frames), in this one process: Sim(3) ATE against ground truth, frames posed, wall
   and CPU seconds (both sides' clocks include reading the frames from disk), and the ratio of
   throughputs. ``--vo-preset`` / ``--vo-set`` choose the VO
   configuration (the ``kitti`` preset runs the sparse frontend, ``default`` the dense one);
   ``--baseline-preset P`` also runs preset P (e.g. ``droid``) and ``--baseline-set KEY=VALUE``
   the sequence's preset with an override (e.g. ``frontend=dense``) for a same-process
   comparison; ``--no-colmap`` skips COLMAP.

Prints a table and writes JSON (``--json``, default ``outputs/bench_vo.json``, with
``--vs-colmap`` ``outputs/bench_vo_vs_colmap.json``); ``--vs-colmap`` ends with the results as one
markdown table (``markdown_table``), the form docs/ and the README show.

Usage: ``.venv/bin/python scripts/bench_vo.py [--quick] [--device cpu|cuda] [--json PATH] [--long-preset sparse]``
       ``.venv/bin/python scripts/bench_vo.py --vs-colmap [--only kitti07] [--baseline-set frontend=dense]``
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MEMORY_TOLERANCE = 0.10  # the long run's bound: memory at frame 2000 within 10 % of frame 500
SAMPLE_EVERY = 100  # frames between memory samples of the long run


def rss_mb() -> float:
    """Current resident set size of this process (MiB), from /proc (Linux)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def in_use_rss_mb() -> float:
    """RSS after returning the free heap to the OS (glibc ``malloc_trim(0)``), MiB.

    glibc keeps freed memory in the process (the mmap threshold grows with the largest freed
    block), so raw RSS at one instant also counts free heap and jumps by hundreds of MB between
    samples; after the trim it is the memory in use. Raw RSS where ``malloc_trim`` is unavailable.
    """
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return rss_mb()


def speed(matcher_name: str, frames: int, device: str, corr_cache_mb: float | None = None) -> dict:
    import torch

    from stvo.data.frame import Frame
    from stvo.data.synthetic import SynthConfig, render_sequence
    from stvo.vo.config import STVOMatcherConfig, preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.factory import make_odometry

    seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=frames, height=240, width=320))
    H, W = seq.images[0].shape[:2]
    if matcher_name == "klt":
        cfg = preset("sparse")
        matcher = None
        note = "sparse frontend (preset sparse): KLT corners, PnP, point BA"
    elif matcher_name == "dis":
        cfg = preset("default")
        matcher = DISMatcher(cfg.dis, device=device)
        note = "DROID default preset"
    else:
        from stvo.vo.matchers.stvo import STVOMatcher

        cfg = preset("default", filter_thresh=0.0, keyframe_thresh=0.0)
        ref = REPO.parent / "shared" / "reference" / "droidnet_seed0_state_dict.pt"
        mcfg = STVOMatcherConfig(weights=str(ref)) if ref.is_file() else STVOMatcherConfig(weights="", allow_random_init=True)
        if corr_cache_mb is not None:
            mcfg.corr_cache_mb = corr_cache_mb
        matcher = STVOMatcher(mcfg, device=device)
        note = ("DROID reference weights (untrained)" if ref.is_file() else "random init") + ", every frame a keyframe"
        cached = matcher.caches_volumes(H // 8, W // 8)
        note += ", cached edge volumes" if cached else ", on-demand correlation"
        matcher_name = "stvo" if cached else "stvo-od"
    vo = make_odometry(cfg, matcher, device, intrinsics=seq.intrinsics)
    base = rss_mb()
    peak = base
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    for k, (ts, im) in enumerate(zip(seq.timestamps, seq.images)):
        vo.track(Frame(float(ts), im, seq.intrinsics, index=k, source_index=k))
        peak = max(peak, rss_mb())
    res = vo.finish()
    dt = time.perf_counter() - t
    out = {"matcher": matcher_name, "frames": frames, "size": f"{H}x{W}", "seconds": dt, "fps": frames / dt,
           "keyframes": len(res.keyframes), "rss_growth_mb": peak - base, "peak_rss_mb": peak, "note": note}
    if device.startswith("cuda"):
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def long_memory(frames: int, probe: int, device: str, preset_name: str = "default") -> dict:
    from stvo.data import open_input
    from stvo.vo.config import preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.factory import make_odometry

    with tempfile.TemporaryDirectory(prefix="bench_vo_") as tmp:
        # rendered in a subprocess so that the sequence never sits in this process's memory
        proc = subprocess.run([sys.executable, "-m", "stvo_map.cli", "synth", "--out", tmp, "--video", "--frames",
                               str(frames), "--trajectory", "handheld"], cwd=REPO,
                              env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)  # its progress bars stay out of the table
        if proc.returncode != 0:
            raise RuntimeError(f"stvo-map synth failed ({proc.returncode}): {proc.stderr[-2000:]}")
        src = open_input(tmp)
        cfg = preset(preset_name)
        matcher = DISMatcher(cfg.dis, device=device) if cfg.frontend == "dense" else None
        vo = make_odometry(cfg, matcher, device, intrinsics=src.intrinsics)
        at_probe = None
        curve = []  # (frame, raw RSS, in-use RSS, seconds so far) every SAMPLE_EVERY frames
        t = time.perf_counter()
        for i, fr in enumerate(src):
            vo.track(fr)
            if (i + 1) % SAMPLE_EVERY == 0 or i + 1 == probe:
                raw = rss_mb()
                curve.append((i + 1, round(raw, 1), round(in_use_rss_mb(), 1), round(time.perf_counter() - t, 1)))
                if i + 1 == probe:
                    at_probe = curve[-1]
        at_end = (frames, round(rss_mb(), 1), round(in_use_rss_mb(), 1))
        dt = time.perf_counter() - t
        res = vo.finish()
        after_terminate = in_use_rss_mb()  # includes the full-trajectory output (filler, keyframe set)
    ratio = at_end[2] / at_probe[2]
    return {"frames": frames, "probe_frame": probe,
            "rss_at_probe_mb": at_probe[2], "rss_at_end_mb": at_end[2],
            "raw_rss_at_probe_mb": at_probe[1], "raw_rss_at_end_mb": at_end[1],
            "rss_after_terminate_mb": after_terminate, "ratio": ratio,
            "within_tolerance": abs(ratio - 1) <= MEMORY_TOLERANCE, "curve": curve,
            "preset": preset_name, "frontend": cfg.frontend,
            "window_slots": vo.window.n if cfg.frontend == "dense" else len(vo.keyframes),
            "archived_keyframes": len(vo.archive) if cfg.frontend == "dense" else len(vo.archived),
            "seconds_per_stage": {k: round(v, 2) for k, v in vo.seconds.items()},
            "keyframes": len(res.keyframes), "fps": frames / dt,
            # steady state: the frames after the probe, over the time they took (no start-up, no terminate)
            "steady_fps": (frames - probe) / max(dt - at_probe[3], 1e-9), "spilled_to_disk": True}


# --vs-colmap sequences: name -> (folder under the shared data, open_input keywords, VO preset)
REAL_SEQUENCES = {
    "kitti06": ("kitti/sequences/06", dict(resize=(616, 184), end=51), "kitti"),
    "kitti07": ("kitti/sequences/07", dict(resize=(616, 184), end=160), "kitti"),
    "kitti07_s2": ("kitti/sequences/07", dict(resize=(616, 184), end=160, stride=2), "kitti"),
    "tartanair_p000": ("tartanair/P000_320x240", dict(end=100), "default"),
}
COLMAP_THREADS = 2  # the COLMAP setting (and the machine's core count)


def _ate(t, T, gt) -> float | None:
    from stvo.errors import STVOError
    from stvo.eval.ate import ate

    try:
        return float(ate(t, T, gt[0], gt[1], align="sim3").rmse)
    except STVOError:
        return None


def vo_real(src, preset_name: str, overrides: list[str], device: str) -> dict:
    """The VO over a frame source (the preset's frontend; dis matcher when dense): ATE, frames posed,
    wall and CPU seconds.

    The clocks include reading and resizing the frames from ``src``, as a user's run does and as
    :func:`colmap_real`'s include COLMAP's (its images are read from ``src`` and written for it
    inside its timer). Reading the frames costs the VO 7 ms of CPU per KITTI frame (1241x376 PNG
    decoded and resized to 616x184), 1.0-1.4 s CPU and 0.65 s wall of a 160-frame KITTI 07 run
    (measured in one process, docs/experiments.md).
    """
    import torch

    from stvo.vo.config import load_preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.factory import make_odometry

    cfg = load_preset(preset_name, overrides)
    torch.manual_seed(cfg.seed)
    t, c = time.perf_counter(), time.process_time()
    matcher = DISMatcher(cfg.dis, device=device) if cfg.frontend == "dense" else None
    vo = make_odometry(cfg, matcher, device, intrinsics=src.intrinsics)
    n_frames = 0
    for fr in src:
        vo.track(fr)
        n_frames += 1
    res = vo.finish()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    gt = src.ground_truth()
    return {"preset": preset_name, "set": overrides, "frontend": cfg.frontend, "frames": n_frames, "posed": int(len(res.timestamps)),
            "keyframes": len(res.keyframes), "ate": _ate(res.timestamps, res.T_wc, gt) if gt else None,
            "seconds": wall, "cpu_seconds": cpu, "fps": n_frames / wall,
            "mean_ba_edges": res.stats.get("mean_ba_edges"), "stages": {k: round(v, 2) for k, v in vo.seconds.items()}}


def colmap_real(src) -> dict:
    from stvo_map.colmap.check import ColmapSfmConfig, run_sfm

    t, c = time.perf_counter(), time.process_time()
    sfm = run_sfm(src, ColmapSfmConfig(num_threads=COLMAP_THREADS), progress=False)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    gt = src.ground_truth()
    out = {"frames": sfm.n_frames, "posed": sfm.n_registered, "seconds": wall, "cpu_seconds": cpu, "ate": None}
    if sfm.ok and gt:
        ct, cT = sfm.registered_trajectory()
        out["ate"] = _ate(ct, cT, gt)
    return out


def vs_colmap(args) -> int:
    from stvo.data import open_input

    data = Path(args.data)
    rows = []
    for name, (rel, kw, preset_name) in REAL_SEQUENCES.items():
        if args.only and name not in args.only:
            continue
        path = data / rel
        if not path.exists():
            print(f"{name}: skipped ({path} not found)")
            continue
        row = {"sequence": name, "selection": {k: list(v) if isinstance(v, tuple) else v for k, v in kw.items()}}
        row["vo"] = vo_real(open_input(str(path), **kw), args.vo_preset or preset_name, args.vo_set, args.device)
        if args.baseline_preset or args.baseline_set:
            row["vo_baseline"] = vo_real(open_input(str(path), **kw), args.baseline_preset or preset_name,
                                         args.baseline_set, args.device)
        if not args.no_colmap:
            row["colmap"] = colmap_real(open_input(str(path), **kw))
        rows.append(row)
        _print_row(row)
    print()
    print(markdown_table(rows))
    out = {"device": args.device, "rows": rows}
    from stvo.utils.atomic import write_text_atomic

    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.json, json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


def _fmt(v, f="{:.3f}") -> str:
    return "-" if v is None else f.format(v)


# Row labels of the markdown table (the sequences and frames REAL_SEQUENCES selects).
SEQUENCE_LABELS = {"kitti06": "KITTI 06 frames 0-50, 616x184", "kitti07": "KITTI 07 frames 0-159, 616x184",
                   "kitti07_s2": "KITTI 07 frames 0-159, stride 2", "tartanair_p000": "TartanAir P000, 100 frames"}


def markdown_table(rows: list[dict]) -> str:
    """The --vs-colmap results as one markdown table (what docs and the README show, and what
    scripts/check_docs.py compares): ATE, frames posed, CPU / wall seconds, throughput ratio."""
    has_base = any("vo_baseline" in r for r in rows)
    has_colmap = any("colmap" in r for r in rows)
    head = ["sequence", "VO (frontend) ATE [m]"] + (["baseline ATE [m]"] if has_base else []) \
        + (["COLMAP ATE [m]"] if has_colmap else []) + ["VO posed"] + (["COLMAP posed"] if has_colmap else []) \
        + ["VO CPU / wall s"] + (["COLMAP CPU / wall s", "throughput VO / COLMAP (CPU; wall)"] if has_colmap else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        vo, c, b = r["vo"], r.get("colmap"), r.get("vo_baseline")
        cells = [SEQUENCE_LABELS.get(r["sequence"], r["sequence"]), f"{_fmt(vo['ate'])} ({vo['frontend']})"]
        if has_base:
            cells.append(_fmt(b["ate"]) if b else "-")
        if has_colmap:
            cells.append(_fmt(c["ate"]) if c else "-")
        cells.append(f"{vo['posed']}/{vo['frames']}")
        if has_colmap:
            cells.append(f"{c['posed']}/{c['frames']}" if c else "-")
        cells.append(f"{vo['cpu_seconds']:.1f} / {vo['seconds']:.1f}")
        if has_colmap:
            if c:
                cells += [f"{c['cpu_seconds']:.1f} / {c['seconds']:.1f}",
                          f"{c['cpu_seconds'] / vo['cpu_seconds']:.2f}x; {c['seconds'] / vo['seconds']:.2f}x"]
            else:
                cells += ["-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _print_row(row: dict) -> None:
    def line(label, r):
        n = r["frames"]
        return (f"{row['sequence']:15s} {label:18s} ATE {_fmt(r['ate'])} m  posed {r['posed']:3d}/{n:3d}  "
                f"{r['seconds']:7.1f} s wall  {r['cpu_seconds']:7.1f} s CPU  {n / r['seconds']:6.2f} frames/s")
    def label(r):
        return f"vo {r['preset']} {r.get('frontend', '')}"

    print(line(label(row["vo"]), row["vo"]))
    if "vo_baseline" in row:
        b = row["vo_baseline"]
        print(line(label(b), b) + f"   CPU speed-up vs {label(b)}: {b['cpu_seconds'] / row['vo']['cpu_seconds']:.2f}x")
    if "colmap" in row:
        c = row["colmap"]
        print(line("colmap", c) + f"   throughput VO / COLMAP: wall {c['seconds'] / row['vo']['seconds']:.2f}x, "
              f"CPU {c['cpu_seconds'] / row['vo']['cpu_seconds']:.2f}x")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="fewer frames (CI smoke run)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=str(REPO / "outputs" / "bench_vo.json"))
    p.add_argument("--skip-stvo", action="store_true", help="only the dis matcher")
    p.add_argument("--skip-speed", action="store_true", help="only the long memory run")
    p.add_argument("--long-preset", default="default", help="VO preset of the long memory run (e.g. sparse)")
    p.add_argument("--skip-sparse", action="store_true", help="no speed row of the sparse frontend")
    p.add_argument("--vs-colmap", action="store_true", help="VO vs COLMAP on the shared real sequences")
    p.add_argument("--data", default=os.environ.get("STVO_SHARED_DATA", str(REPO.parent / "shared" / "data")))
    p.add_argument("--only", nargs="*", choices=list(REAL_SEQUENCES), help="--vs-colmap: these sequences")
    p.add_argument("--vo-preset", help="--vs-colmap: VO preset (default: kitti for KITTI, default otherwise)")
    p.add_argument("--vo-set", action="append", default=[], metavar="KEY=VALUE", help="--vs-colmap: VO override")
    p.add_argument("--baseline-preset", help="--vs-colmap: also run the VO with this preset (e.g. droid)")
    p.add_argument("--baseline-set", action="append", default=[], metavar="KEY=VALUE",
                   help="--vs-colmap: also run the VO with the sequence's preset (or --baseline-preset) and this "
                        "override, e.g. frontend=dense")
    p.add_argument("--no-colmap", action="store_true", help="--vs-colmap: VO only")
    args = p.parse_args(argv)
    import torch

    if args.vs_colmap:
        torch.set_num_threads(1)  # the VO on one thread (COLMAP gets COLMAP_THREADS)
        if args.json == str(REPO / "outputs" / "bench_vo.json"):
            args.json = str(REPO / "outputs" / "bench_vo_vs_colmap.json")
        return vs_colmap(args)

    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    n_speed = 40 if args.quick else 120
    n_stvo = 10 if args.quick else 20
    long_n, probe = (600, 150) if args.quick else (2000, 500)
    # the long run goes first: memory freed by earlier runs stays in the heap (RSS does not shrink)
    # and would hide growth
    mem = long_memory(long_n, probe, args.device, args.long_preset)
    rows = []
    if not args.skip_speed:
        rows.append(speed("dis", n_speed, args.device))
        if not args.skip_sparse:
            rows.append(speed("klt", n_speed, args.device))
        if not args.skip_stvo:
            rows.append(speed("stvo", n_stvo, args.device))
            # baseline in the same process: the memory-light on-demand lookup (no cached volumes)
            rows.append(speed("stvo", n_stvo, args.device, corr_cache_mb=0.0))
    print(f"{'matcher':8s} {'frames':>6s} {'fps':>8s} {'keyframes':>9s} {'RSS growth MB':>14s}  note")
    for r in rows:
        print(f"{r['matcher']:8s} {r['frames']:6d} {r['fps']:8.2f} {r['keyframes']:9d} {r['rss_growth_mb']:14.1f}  {r['note']}")
    by = {r["matcher"]: r for r in rows}
    if "stvo" in by and "stvo-od" in by:
        print(f"speed ratios: dis / stvo {by['dis']['fps'] / by['stvo']['fps']:.1f}x; "
              f"stvo cached volumes / on-demand {by['stvo']['fps'] / by['stvo-od']['fps']:.2f}x")
    if "klt" in by:
        print(f"speed ratio: sparse frontend / dense dis {by['klt']['fps'] / by['dis']['fps']:.1f}x")
    print(f"long run ({mem['frames']} frames, preset {mem['preset']}, {mem['frontend']} frontend): RSS in use {mem['rss_at_probe_mb']:.0f} MB at frame {mem['probe_frame']}, "
          f"{mem['rss_at_end_mb']:.0f} MB at the end (raw {mem['raw_rss_at_probe_mb']:.0f} / {mem['raw_rss_at_end_mb']:.0f} MB) (ratio {mem['ratio']:.3f}, "
          f"{'OK' if mem['within_tolerance'] else 'OVER'} the 10 % bound), {mem['fps']:.1f} frames/s "
          f"({mem['steady_fps']:.1f} after frame {mem['probe_frame']}), "
          f"{mem['keyframes']} keyframes; {mem['rss_after_terminate_mb']:.0f} MB after terminate (full output)")
    out = {"device": args.device, "quick": args.quick, "speed": rows, "long_memory": mem}
    from stvo.utils.atomic import write_text_atomic

    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.json, json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0 if mem["within_tolerance"] else 1


if __name__ == "__main__":
    sys.exit(main())
