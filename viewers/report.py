"""``report.html``: one self-contained page that shows a run folder (images embedded, no external URL).

Sections, in this order (each an element with that ``id``, present when its data is):

  summary    input, frames, keyframes, matcher, ATE, map size, warning count, at a glance
  map        the map renders and the map's numbers and metrics (map/map.json, render/map.png)
  accuracy   ATE statistics and the trajectory figures against the ground truth (ate.json, render/)
  depth      the keyframe depth strip (render/depth_*.png)
  colmap     the COLMAP cross-check (colmap_check.json)
  stages     seconds, frames/s and peak memory per stage (run, fuse, colmap-check, render)
  warnings   every warning of every stage
  inputs     the run's inputs and settings (run.json)
  files      a link to every output (relative, so the folder can be moved or zipped)

The page is plain HTML + CSS (no script): it reads on a laptop and, with the images scaling to the
width and tables scrolling sideways, on a phone.

Only files are read: this module does not import the mapping package.
"""
from __future__ import annotations

import base64
import html
import os
from pathlib import Path

from stvo.utils.atomic import write_text_atomic
from stvo.io.run_dir import MAP_DIR, MAP_RENDERS, OUTPUT_DESCRIPTIONS, RENDER_DIR, REPORT_FILE, RunDir

# pictures first (people would rather look than read), then numbers, then the details
SECTION_ORDER = ("summary", "map", "accuracy", "depth", "colmap", "stages", "warnings", "inputs", "files")
CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#222;background:#fafafa;line-height:1.4}
main{max-width:1100px;margin:0 auto;padding:12px}
h1{font-size:1.5em;margin:.4em 0}h2{font-size:1.2em;border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.4em}
section{background:#fff;border:1px solid #e4e4e4;border-radius:6px;padding:8px 14px;margin:12px 0}
img{max-width:100%;height:auto;display:block;margin:6px 0;border:1px solid #eee}
.scroll{overflow-x:auto}table{border-collapse:collapse;font-size:.92em;max-width:100%}
td,th{border-bottom:1px solid #eee;padding:3px 10px 3px 0;text-align:left;vertical-align:top;overflow-wrap:anywhere}
th{font-weight:600;color:#555}td.num{text-align:right;font-variant-numeric:tabular-nums}
.cards{display:flex;flex-wrap:wrap;gap:8px}.card{flex:1 1 140px;background:#f3f6fb;border-radius:6px;padding:6px 10px}
.card b{display:block;font-size:1.25em}.strip{display:flex;flex-wrap:wrap;gap:6px}
.strip figure{flex:1 1 200px;margin:0}.strip figcaption{font-size:.85em;color:#555}
.warn{color:#8a5200}ul{padding-left:1.2em}code{word-break:break-all}
@media (max-width:600px){main{padding:4px}section{padding:6px 8px}h1{font-size:1.25em}}
"""


def _e(x) -> str:
    return html.escape(str(x))


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)) and len(v) <= 8 and all(isinstance(x, (int, float)) for x in v):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    rows = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            rows += _flatten(v, key + ".")
        elif isinstance(v, list) and v and isinstance(v[0], list):
            continue  # matrices (alignment) are not for reading
        else:
            rows.append((key, v))
    return rows


def _table(rows, header: tuple[str, ...] | None = None) -> str:
    head = "<tr>" + "".join(f"<th>{_e(h)}</th>" for h in header) + "</tr>" if header else ""
    body = "".join(
        "<tr>" + "".join(
            f'<td class="num">{_e(_fmt(c))}</td>' if isinstance(c, (int, float)) and not isinstance(c, bool)
            else f"<td>{_e(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f'<div class="scroll"><table>{head}{body}</table></div>'


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    mime = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
    return f'<img src="data:{mime};base64,{data}" alt="{_e(alt)}" loading="lazy">'


def _section(sid: str, title: str, body: str) -> str:
    return f'<section id="{sid}"><h2>{_e(title)}</h2>{body}</section>'


def _stages(run: dict | None, fmap: dict | None, colmap: dict | None, render: dict | None) -> list[tuple]:
    rows = []
    if run:
        s = run.get("seconds") or {}
        fps = run.get("frames_per_second")
        rows.append(("run (visual odometry)", s.get("total"), None if fps is None else f"{fps:.3g} frames/s",
                     run.get("peak_memory_mb")))
    if fmap:
        sec = fmap.get("seconds")
        kps = f"{fmap['keyframes'] / sec:.3g} keyframes/s" if sec and fmap.get("keyframes") else None
        rows.append(("fuse", sec, kps, fmap.get("peak_memory_mb")))
    if colmap:
        rows.append(("colmap-check", colmap.get("seconds_total"), None, colmap.get("peak_memory_mb")))
    if render:
        rows.append(("render", render.get("seconds"), None, render.get("peak_memory_mb")))
    return [tuple("-" if c is None else c for c in r) for r in rows]


def _files(run_dir: Path, out: Path) -> list[tuple[str, str]]:
    """``(relative href, description)`` of every output in the run folder (and its map/render)."""
    entries: list[tuple[str, str]] = []
    seen = set()

    def add(p: Path, what: str):
        rel = os.path.relpath(p, out.parent).replace(os.sep, "/")
        if rel not in seen and p.exists():
            seen.add(rel)
            entries.append((rel + ("/" if p.is_dir() else ""), what))

    for name, what in OUTPUT_DESCRIPTIONS.items():
        add(run_dir / name, what)
    rd = RunDir(run_dir)
    for folder in (run_dir, rd.map_dir().path, rd.render_dir().path):
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                if p.name.startswith(".") or p.name == REPORT_FILE or p.name in (MAP_DIR, RENDER_DIR):
                    continue
                add(p, "render" if folder.name == RENDER_DIR else "output")
    return entries


def build_report(run_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                 render_dir: str | os.PathLike | None = None, title: str | None = None) -> str:
    """The report page of ``run_dir`` as an HTML string (links relative to ``out``)."""
    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    out = Path(out) if out is not None else rd.report
    rend = rd.render_dir(render_dir)
    run = rd.read_info()
    ate = rd.read_ate()
    fmap = rd.map_dir().read_summary()
    colmap = rd.read_colmap_check()
    render = rend.read_record()
    inputs = (run or {}).get("inputs") or {}
    parts: dict[str, str] = {}

    warnings = [("run", w) for w in (run or {}).get("warnings") or []]
    if run and run.get("error"):
        warnings.append(("run", run["error"]))
    warnings += [("fuse", w) for w in (fmap or {}).get("warnings") or []]
    if colmap and colmap.get("status") not in (None, "ok"):
        warnings.append(("colmap-check", colmap.get("message") or colmap.get("status")))
    warnings += [("render", w) for w in (render or {}).get("warnings") or []]
    # summary
    cards = []
    if run:
        cards += [("frames", run.get("frames")), ("keyframes", run.get("keyframes")),
                  ("matcher", (run.get("matcher") or {}).get("name")), ("frames/s", run.get("frames_per_second"))]
    if ate and "rmse" in ate:
        cards.append(("ATE RMSE (Sim3)", ate["rmse"]))
    if fmap:
        st = fmap.get("stats") or {}
        cards += [("mesh faces", st.get("faces")), ("points", st.get("points"))]
    status = (run or {}).get("status", f"no {rd.info.name}")
    partial = " (partial: stopped by Ctrl-C)" if (run or {}).get("partial") else ""
    summary = (f"<p>Input <code>{_e(inputs.get('input', '?'))}</code> ({_e(inputs.get('format', '?'))}), "
               f"status <b>{_e(status)}</b>{_e(partial)}.</p>")
    if warnings:
        summary += f'<p class="warn"><a href="#warnings">{len(warnings)} warning(s)</a>: see below.</p>'
    summary += '<div class="cards">' + "".join(
        f'<div class="card">{_e(k)}<b>{_e(_fmt(v))}</b></div>' for k, v in cards if v is not None) + "</div>"
    parts["summary"] = _section("summary", "Summary", summary)

    if run:
        rows = [(k, v) for k, v in _flatten(inputs)]
        rows += [("matcher", (run.get("matcher") or {}).get("name")), ("matcher choice", (run.get("matcher") or {}).get("why")),
                 ("preset", run.get("preset")), ("device", run.get("device")), ("version", run.get("version"))]
        body = _table(rows)
        if run.get("config"):
            body += "<details><summary>VO settings</summary>" + _table(_flatten(run["config"])) + "</details>"
        parts["inputs"] = _section("inputs", "Inputs and settings", body)
    stages = _stages(run, fmap, colmap, render)
    if stages:
        body = _table(stages, ("stage", "seconds", "rate", "peak memory (MiB)"))
        sec = (run or {}).get("seconds") or {}
        inner = [(k, v) for k, v in sec.items() if k not in ("total",)]
        if inner:
            body += "<p>Run stages (seconds):</p>" + _table(inner)
        parts["stages"] = _section("stages", "Time and memory per stage", body)

    figs = [p for p in (rend.trajectory, rend.trajectory_error) if p.is_file()]
    if ate or figs:
        body = ""
        if ate and "rmse" in ate:
            body += _table([(k, ate[k]) for k in ("rmse", "mean", "median", "max", "n_matched", "scale", "gt_path_length")
                            if k in ate], ("ATE (Sim3-aligned, ground-truth units)", "value"))
        elif ate and "error" in ate:
            body += f'<p class="warn">ATE not computed: {_e(ate["error"])}</p>'
        else:
            body += "<p>No ground truth: the trajectory is drawn as estimated.</p>"
        body += "".join(_img(p, p.stem.replace("_", " ")) for p in figs)
        parts["accuracy"] = _section("accuracy", "Trajectory and accuracy", body)
    if colmap:
        body = f"<p>Status <b>{_e(colmap.get('status'))}</b>{(': ' + _e(colmap['message'])) if colmap.get('message') else ''}</p>"
        body += _table(_flatten({"colmap": colmap.get("colmap") or {}, "comparison": colmap.get("comparison") or {}}))
        parts["colmap"] = _section("colmap", "COLMAP cross-check", body)
    renders = [p for p in map(rend.image, MAP_RENDERS) if p.is_file()]
    if fmap or renders:
        body = "".join(_img(p, p.stem) for p in renders)
        if rend.video.is_file():
            body += (f'<p>Fly-through video: <a href="{_e(os.path.relpath(rend.video, out.parent))}">'
                     f'{_e(rend.video.name)}</a></p>')
        if fmap:
            keep = {k: v for k, v in fmap.items() if k not in ("outputs", "metrics", "warnings")}
            body += _table(_flatten(keep))
            if fmap.get("metrics"):
                body += "<p>Map metrics against the reference:</p>" + _table(_flatten(fmap["metrics"]))
        parts["map"] = _section("map", "Map", body)
    depths = rend.depth_images()
    if depths:
        body = '<div class="strip">' + "".join(
            f"<figure>{_img(p, p.stem)}<figcaption>frame {int(p.stem.split('_')[1])}</figcaption></figure>" for p in depths
        ) + "</div><p>Inverse depth, one colour range for all keyframes (near: red, far: blue, no depth: black).</p>"
        parts["depth"] = _section("depth", "Keyframe depth", body)
    body = ("<ul>" + "".join(f'<li class="warn"><b>{_e(s)}</b>: {_e(w)}</li>' for s, w in warnings) + "</ul>") if warnings \
        else "<p>No warnings.</p>"
    parts["warnings"] = _section("warnings", f"Warnings ({len(warnings)})", body)
    files = _files(run_dir, out)
    body = "<ul>" + "".join(f'<li><a href="{_e(h)}">{_e(h)}</a> <small>{_e(w)}</small></li>' for h, w in files) + "</ul>"
    parts["files"] = _section("files", "Files", body)

    src_name = Path(inputs["input"]).name if inputs.get("input") else None
    name = title or (f"STVO-Map: {src_name} ({run_dir.resolve().name})" if src_name else f"STVO-Map: {run_dir.resolve().name}")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_e(name)}</title><style>{CSS}</style></head>"
            f"<body><main><h1>{_e(name)}</h1>{''.join(parts[k] for k in SECTION_ORDER if k in parts)}</main></body></html>\n")


def write_report(run_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                 render_dir: str | os.PathLike | None = None) -> Path:
    """Write ``report.html`` (default ``run_dir/report.html``) atomically; returns its path."""
    out = Path(out) if out is not None else RunDir(run_dir).report
    write_text_atomic(out, build_report(run_dir, out, render_dir))
    return out
