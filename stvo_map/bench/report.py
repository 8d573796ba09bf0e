"""Benchmark tables in the paper's layout: one row per method, one column per sequence, then the mean.

A sequence that failed (tracking lost, or under 90% of its frames posed) shows "-", as in the
paper, and makes the row's mean "-" too (the paper's tables do the same). Written files:

  bench.md              one table per metric (ATE [m]; RPE; on KITTI its translation / rotation drift)
  bench.json            the protocol, every run's scores and errors, the tables, missing sequences
  bench_<metric>.csv    each table, same layout (empty cell for "-")
  bench_runs.csv        one line per run (method, sequence, run, status, all metrics, error)
  bench_ate.png         bar chart of the ATE table (failed sequences marked "-")
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from stvo.utils.atomic import atomic_path, write_json_atomic, write_text_atomic
from stvo_map.bench.runner import aggregate, method_label
from stvo_map.bench.scoring import METRICS

FAILED = "-"  # the paper's mark for a failed sequence
NOT_APPLICABLE = "n/a"  # the runs succeeded but the metric does not apply (KITTI drift under 100 m)
# Decimals of the tables: the paper prints ATE with 3 decimals (TUM, EuRoC, ETH3D) and 2 on KITTI.
DECIMALS = {"kitti": 2}
DEFAULT_DECIMALS = 3
RUN_FIELDS = ["method", "sequence", "run", "status", "ate", "ate_scale", "rpe_trans", "rpe_rot_deg", "t_err_pct",
              "r_err_deg_per_100m", "posed_fraction", "n_matched", "seconds", "error"]


def _columns(record: dict) -> list[str]:
    return [s for s in record["sequences"] if s not in record["missing"]]


def _metrics_of(record: dict) -> list[str]:
    keys = ["ate", "rpe_trans", "rpe_rot_deg"]
    if record["dataset"] == "kitti":
        keys += ["t_err_pct", "r_err_deg_per_100m"]
    return keys


def table(record: dict, key: str) -> dict:
    """``{method: {sequence: value | None, ..., "Avg": value | None}}`` for one metric."""
    cols = _columns(record)
    out = {}
    for m in record["methods"]:
        row = {s: aggregate(record["results"][m].get(s, []), key) for s in cols}
        vals = list(row.values())
        row["Avg"] = float(np.mean(vals)) if vals and all(v is not None for v in vals) else None  # NaN stays NaN
        out[m] = row
    return out


def _fmt(v: float | None, decimals: int) -> str:
    if v is None:
        return FAILED
    return NOT_APPLICABLE if np.isnan(v) else f"{v:.{decimals}f}"


def markdown(record: dict) -> str:
    dec = DECIMALS.get(record["dataset"], DEFAULT_DECIMALS)
    cols = _columns(record)
    p = record["protocol"]
    lines = [f"# Benchmark: {record['dataset']}", "",
             f"Protocol: resize {p['resize'] or 'native'}, stride {p['stride']}, preset {p['preset']}, "
             f"{p['align'].upper()}-aligned, mean of {p['runs']} run(s)"
             + (f", first {p['max_frames']} frames" if p.get("max_frames") else "") + f" ({p['origin']}).",
             "A sequence that failed (tracking lost, or under 90% of its frames posed) is shown as '-'; "
             "'n/a': the metric does not apply (KITTI drift needs 100 m of trajectory).", ""]
    for key in _metrics_of(record):
        title, unit = METRICS[key]
        t = table(record, key)
        lines += [f"## {title} [{unit}]", "", "| | " + " | ".join(cols + ["Avg"]) + " |",
                  "|---" * (len(cols) + 2) + "|"]
        for m, row in t.items():
            lines.append(f"| {method_label(record, m)} | " + " | ".join(_fmt(row[c], dec) for c in cols + ["Avg"]) + " |")
        lines.append("")
    if record["missing"]:
        lines += ["## Missing sequences", ""] + [f"- {s}: {why}" for s, why in record["missing"].items()] + [""]
    fails = [(m, s, i, r.get("error")) for m in record["methods"] for s, runs in record["results"][m].items()
             for i, r in enumerate(runs) if r.get("status") != "ok" and s not in record["missing"]]
    if fails:
        lines += ["## Failed runs", ""] + [f"- {method_label(record, m)} {s} run {i}: {e}" for m, s, i, e in fails] + [""]
    if record.get("interrupted"):
        lines += ["**Interrupted (Ctrl-C): the tables hold the runs finished so far.**", ""]
    return "\n".join(lines)


def _csv_cell(v: float | None) -> str | float:
    if v is None:
        return FAILED
    return NOT_APPLICABLE if np.isnan(v) else v


def _csv_text(rows: list[list]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def bar_chart(record: dict, path: Path) -> None:
    """Grouped bars of the ATE table (one group per sequence, one bar per method); "-" where failed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = table(record, "ate")
    cols = _columns(record) + ["Avg"]
    methods = list(t)
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(cols)), 4.0), dpi=100)
    x = np.arange(len(cols))
    for i, m in enumerate(methods):
        vals = [t[m][c] for c in cols]
        xs = x - 0.4 + width * (i + 0.5)
        ax.bar(xs, [0.0 if v is None or np.isnan(v) else v for v in vals], width, label=method_label(record, m))
        for xi, v in zip(xs, vals):
            if v is None or np.isnan(v):
                ax.text(xi, 0.0, FAILED if v is None else NOT_APPLICABLE, ha="center", va="bottom",
                        fontsize=12, fontweight="bold")
    ax.set_xticks(x, cols, rotation=30 if len(cols) > 6 else 0)
    ax.set_ylabel("ATE [m]")
    ax.set_title(f"{record['dataset']}: ATE ({record['protocol']['align'].upper()}-aligned)")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def write_reports(record: dict, out: Path) -> list[str]:
    """Write the tables, the JSON record, the CSVs and the chart into ``out``; returns the file names."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    md = markdown(record)
    write_text_atomic(out / "bench.md", md + "\n")
    written.append("bench.md")
    tables = {}
    cols = _columns(record)
    for key in _metrics_of(record):
        t = table(record, key)
        # JSON: null for a failed cell ("-"), "n/a" where the metric does not apply (NaN is not JSON)
        tables[key] = {m: {c: (NOT_APPLICABLE if v is not None and np.isnan(v) else v) for c, v in row.items()}
                       for m, row in t.items()}
        rows = [["method"] + cols + ["Avg"]] + [[method_label(record, m)] + [_csv_cell(row[c])
                                                                           for c in cols + ["Avg"]] for m, row in t.items()]
        write_text_atomic(out / f"bench_{key}.csv", _csv_text(rows))
        written.append(f"bench_{key}.csv")
    runs = [RUN_FIELDS] + [[m, s, i] + [r.get(f) for f in RUN_FIELDS[3:]]
                           for m in record["methods"] for s, rs in record["results"][m].items() for i, r in enumerate(rs)]
    write_text_atomic(out / "bench_runs.csv", _csv_text(runs))
    written.append("bench_runs.csv")
    if cols:
        bar_chart(record, out / "bench_ate.png")
        written.append("bench_ate.png")
    write_json_atomic(out / "bench.json", {**record, "tables": tables, "outputs": written + ["bench.json"]})
    written.append("bench.json")
    return written
