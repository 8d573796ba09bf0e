"""The terminal summary of ``stvo-map run`` and ``stvo-map all``: what a person reads.

At the start (:func:`start_lines`): the input, its frame count, the working size and how it was
chosen, the intrinsics and their source, the frontend and the matcher with the reason. At the end
(:func:`run_end_lines`, :func:`all_end_lines`): time per stage, frames posed, tracking breaks,
warnings and the files written. Everything comes from ``run.json`` / ``map.json`` (the same
numbers the files keep), so the lines and the files never disagree.

Example:
    >>> print_lines(start_lines(info))       # info: the run.json dict
    stvo-map run: input  /data/box (images), 64 frames
    ...
"""
from __future__ import annotations

import sys
from pathlib import Path

from stvo.io.run_dir import RUN_JSON

# Warnings listed one per line at the end; more are counted (all are in run.json).
MAX_WARNINGS_SHOWN = 5
# Stages of run.json "seconds" shown at the end (the VO's inner clocks stay in run.json).
# "finish": from the last frame to the end (final BA, the last frames' poses, the track refinement);
# "global_opt": the global optimization after the VO (stvo.globalopt), not counted in "finish".
RUN_STAGES = ("open", "tracking", "quality", "finish", "refine", "global_opt", "total")


def _fmt_s(s) -> str:
    s = float(s)
    return f"{s:.1f} s" if s < 120 else f"{int(s // 60)}m{s % 60:04.1f}s"


def _intrinsics_line(inp: dict) -> str:
    k = ", ".join(f"{v:.1f}" for v in inp.get("intrinsics", []))
    src = inp.get("intrinsics_source")
    if src is None:
        src = ("--calib " + inp["calib"]) if inp.get("calib") else ("given" if inp.get("intrinsics_arg") else
                                                                     "the input's own")
    if isinstance(src, dict):  # a structured record: its kind and detail
        src = ", ".join(f"{v}" for v in src.values() if v not in (None, ""))
    note = inp.get("intrinsics_note") or ""
    detail = note.split(": ", 1)[1] if note.startswith("intrinsics: ") and src in ("exif", "calib auto") else ""
    detail = detail[len(src):].strip() if detail.startswith(src) else detail  # "calib auto (pinhole, ...)"
    sep = " " if detail.startswith("(") else "; "  # "calib auto (pinhole, ...)", "exif; EXIF 35 mm ..."
    return f"fx, fy, cx, cy = {k} (source: {src}{sep + detail if detail else ''})"


def start_lines(info: dict, prefix: str = "stvo-map run") -> list[str]:
    """What the run is about to do, from the ``run.json`` dict built before tracking."""
    inp = info.get("inputs", {})
    m = info.get("matcher", {})
    cfg = info.get("config", {})
    n = inp.get("frames_selected")
    sel = [f"stride {inp['stride']}"] if inp.get("stride", 1) != 1 else []
    sel += [f"at most {inp['max_frames']}"] if inp.get("max_frames") else []
    W, H = inp.get("working_size", (0, 0))
    native = inp.get("native_size")
    resize = inp.get("resize") or "native"
    size = f"{W}x{H} ({resize}" + (f"; input {native[0]}x{native[1]})" if native else ")")
    requested = m.get("requested", "auto")
    matcher = f"{requested} -> {m.get('name')}: {m.get('why')}" if requested == "auto" else f"{m.get('name')} (requested)"
    return [
        f"{prefix}: input    {inp.get('input')} ({inp.get('format')}), {n} frames" + (f" ({', '.join(sel)})" if sel else ""),
        f"{prefix}: size     {size}",
        f"{prefix}: camera   {_intrinsics_line(inp)}",
        f"{prefix}: frontend {cfg.get('frontend', '?')} (preset {info.get('preset')}), matcher {matcher}, "
        f"device {info.get('device')}",
    ]


def breaks_text(breaks: list[dict]) -> str:
    """``"none"`` or the spans: ``"2: frames 20 (lost), 41-43 (weak)"``."""
    if not breaks:
        return "none"
    parts = [f"{b['start']}" + (f"-{b['end']}" if b["end"] != b["start"] else "") + f" ({b['state']})" for b in breaks]
    return f"{len(breaks)}: frames " + ", ".join(parts)


def _warning_lines(prefix: str, warnings: list[str]) -> list[str]:
    if not warnings:
        return [f"{prefix}: warnings none"]
    lines = [f"{prefix}: warnings {len(warnings)}"]
    lines += [f"{prefix}:   - {w}" for w in warnings[:MAX_WARNINGS_SHOWN]]
    if len(warnings) > MAX_WARNINGS_SHOWN:
        lines.append(f"{prefix}:   ... {len(warnings) - MAX_WARNINGS_SHOWN} more in {RUN_JSON}")
    return lines


def run_end_lines(info: dict, out: str | Path, prefix: str = "stvo-map run") -> list[str]:
    """What the run did, from the final ``run.json`` dict."""
    sec = dict(info.get("seconds", {}))
    if {"open", "tracking", "total"} <= set(sec):  # after the last frame: final BA, filler, refinement
        sec["finish"] = max(0.0, sec["total"] - sec["open"] - sec["tracking"] - sec.get("global_opt", 0.0))
    stages = ", ".join(f"{k} {_fmt_s(sec[k])}" for k in RUN_STAGES if k in sec)
    q = info.get("tracking_quality", {}).get("counts")
    frames = f"{info.get('frames')} of {info.get('inputs', {}).get('frames_selected')} posed, " \
             f"{info.get('keyframes')} keyframes"
    fps = info.get("frames_per_second")
    frames += f", {fps:.1f} frames/s" if fps else ""
    if q:
        frames += f" (tracking ok {q['ok']}, weak {q['weak']}, lost {q['lost']})"
    lines = [f"{prefix}: time     {stages}", f"{prefix}: frames   {frames}" + (" [partial]" if info.get("partial") else "")]
    ate = info.get("ate")
    if ate and "rmse" in ate:
        lines.append(f"{prefix}: ATE      {ate['rmse']:.4f} (Sim3, {ate['n_matched']} poses)")
    lines.append(f"{prefix}: breaks   {breaks_text(info.get('tracking_breaks', []))}")
    reloc = info.get("online_relocalizations") or []
    if reloc:  # lost frames the VO posed against an earlier keyframe while tracking
        lines.append(f"{prefix}: reloc    {len(reloc)} lost frame(s) relocalized online: "
                     + ", ".join(f"frame {r['frame']} on keyframe {r['keyframe']} ({r['inliers']} inliers)"
                                 for r in reloc))
    go = info.get("global_opt")
    if go:  # the global optimization after the VO (stvo.globalopt)
        lines.append(f"{prefix}: global   {go['loops']} loops, {go['relocalizations']} relocalizations, "
                     f"{go['segments']} segment(s) ({go['merged']} merged)")
    lines += _warning_lines(prefix, info.get("warnings", []))
    lines.append(f"{prefix}: files    {Path(out)}/: {', '.join(info.get('outputs', []))}")
    return lines


def all_end_lines(run_info: dict, map_info: dict | None, stage_seconds: dict, files: list[str],
                  prefix: str = "[all]") -> list[str]:
    """The closing summary of ``stvo-map all``: every stage's wall time (``stage_seconds``), the
    run's frames and breaks, the warnings of run and fuse, the files (``files``: paths)."""
    stages = ", ".join(f"{k} {_fmt_s(v)}" for k, v in stage_seconds.items())
    q = run_info.get("tracking_quality", {}).get("counts")
    frames = f"{run_info.get('frames')} of {run_info.get('inputs', {}).get('frames_selected')} posed, " \
             f"{run_info.get('keyframes')} keyframes"
    if q:
        frames += f" (tracking ok {q['ok']}, weak {q['weak']}, lost {q['lost']})"
    warnings = list(run_info.get("warnings", []))
    if map_info:
        warnings += [f"fuse: {w}" for w in (map_info.get("depth", {}).get("warnings") or [])]
    lines = [f"{prefix} time     {stages}", f"{prefix} frames   {frames}",
             f"{prefix} breaks   {breaks_text(run_info.get('tracking_breaks', []))}"]
    lines += [ln.replace(f"{prefix}:", prefix, 1) for ln in _warning_lines(prefix, warnings)]
    lines += [f"{prefix} files    {f}" for f in files]
    return lines


def print_lines(lines: list[str], file=None) -> None:
    """Print ``lines`` to ``file`` (default stderr, beside the progress bars)."""
    f = file or sys.stderr
    for ln in lines:
        print(ln, file=f)
    f.flush()
