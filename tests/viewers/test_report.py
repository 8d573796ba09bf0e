"""report.html of run folders the demo does not produce: a COLMAP check that failed, a partial run,
text that must be escaped; nothing external, sections only where their data is."""
from __future__ import annotations

import json
from html.parser import HTMLParser

from viewers.report import build_report, write_report


class _Tags(HTMLParser):
    def __init__(self):
        super().__init__()
        self.sections, self.scripts, self.urls = [], 0, []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a.get("id"))
        if tag == "script":
            self.scripts += 1
        self.urls += [v for k, v in attrs if k in ("href", "src") and v]


def test_partial_run_with_a_failed_colmap_check(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    warning = "odd input <script>alert(1)</script> & more"
    (run / "run.json").write_text(json.dumps({
        "inputs": {"input": "/data/clip.mp4", "format": "video"}, "matcher": {"name": "dis"},
        "status": "ok", "partial": True, "frames": 40, "keyframes": 5, "frames_per_second": 3.5,
        "peak_memory_mb": 512.0, "seconds": {"total": 12.5, "frontend": 8.0}, "warnings": [warning],
    }))
    (run / "trajectory_tum.txt").write_text("0 0 0 0 0 0 0 1\n")
    (run / "colmap_check.json").write_text(json.dumps({
        "status": "too_few_registered", "message": "COLMAP registered only 2 of 40 frames",
        "colmap": {"registered": 2, "frames": 40}, "comparison": None, "seconds_total": 3.0, "peak_memory_mb": 600.0,
    }))
    path = write_report(run)
    html = path.read_text()
    tags = _Tags()
    tags.feed(html)
    assert tags.sections == ["summary", "colmap", "stages", "warnings", "inputs", "files"]  # no map, no figures
    assert tags.scripts == 0 and "&lt;script&gt;" in html  # user text is escaped, never run
    assert "partial" in html and "COLMAP registered only 2 of 40 frames" in html
    assert "Warnings (2)" in html  # the run's warning and the failed check
    assert sorted(tags.urls) == ["#warnings", "colmap_check.json", "run.json", "trajectory_tum.txt"]
    assert "12.5" in html and "3.5 frames/s" in html and "600" in html  # stage table


def test_links_are_relative_to_where_the_report_is(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"status": "ok", "warnings": []}))
    html = build_report(run, out=tmp_path / "elsewhere" / "r.html")
    assert 'href="../run/run.json"' in html and "No warnings." in html
