"""scripts/check_docs.py: every number-bearing table of the README and docs/ names its command, the
cheap commands reproduce their tables, and a number changed by hand makes the check fail."""
from __future__ import annotations

import importlib.util
import io
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _checker():
    spec = importlib.util.spec_from_file_location("check_docs", REPO / "scripts" / "check_docs.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["check_docs"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


check_docs = _checker()
PAGES = check_docs.default_pages()
# Pages whose tables do not carry produced-by markers yet, each being rewritten by its own piece of
# work: expected to fail until then (an XPASS says the entry can go).
PENDING: dict[str, str] = {}  # page -> why it may fail for now (xfail); empty: every page must pass


def _page_param(p: Path):
    rel = str(p.relative_to(REPO))
    marks = [pytest.mark.xfail(reason=PENDING[rel], strict=False)] if rel in PENDING else []
    return pytest.param(p, id=rel, marks=marks)


@pytest.mark.parametrize("page", [_page_param(p) for p in PAGES])
def test_page_passes_fast_check(page):
    out = io.StringIO()
    failures = check_docs.check([page], fast=True, out=out)
    assert failures == 0, (out.getvalue() + "\nafter a change of the code a table prints (a config field, a preset, a "
                           f"protocol), rewrite it: .venv/bin/python scripts/check_docs.py --fast --update {page}")


def _cheap_table_page():
    """A reference page with a cheap table (the quickest: one read from the code, not a VO run),
    and that table."""
    found = []
    for page in [p for p in PAGES if str(p.relative_to(REPO)) not in PENDING]:
        for t in check_docs.parse_tables(page.read_text(encoding="utf-8"), page):
            if t.command and t.cheap and check_docs.number_bearing(t):
                found.append((page, t))
    assert found, "no page has a cheap produced-by table"
    quick = [(p, t) for p, t in found if "doc_tables.py presets" in t.command]
    return (quick or found)[0]


def test_changed_number_fails(tmp_path):
    page, table = _cheap_table_page()
    lines = page.read_text(encoding="utf-8").splitlines(keepends=True)
    # change the first number (outside code spans) of the table's first number-bearing body row
    for k in range(table.line + 1, table.line + 1 + len(table.rows)):
        cells = lines[k].split("|")
        for c, cell in enumerate(cells):
            plain = check_docs.CODE_SPAN.sub("", cell)
            m = check_docs.NUMBER.search(plain)
            if m and "`" not in cell:
                cells[c] = cell[:m.start()] + str(float(m.group()) + 7.25) + cell[m.end():]
                lines[k] = "|".join(cells)
                break
        else:
            continue
        break
    else:
        pytest.fail("no number outside code spans in the cheap table")
    copy = tmp_path / page.name
    copy.write_text("".join(lines), encoding="utf-8")
    # the unchanged page passes, the changed copy fails (through the command line, as a user runs it)
    ok = subprocess.run([sys.executable, str(REPO / "scripts" / "check_docs.py"), "--fast", str(page)],
                        capture_output=True, text=True, cwd=REPO)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    bad = subprocess.run([sys.executable, str(REPO / "scripts" / "check_docs.py"), "--fast", str(copy)],
                         capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 1, bad.stdout + bad.stderr
    assert re.search(r"FAIL .*doc [-0-9.e+]+, output", bad.stdout), bad.stdout
    # --update writes the command's table back: the copy is the page again
    upd = subprocess.run([sys.executable, str(REPO / "scripts" / "check_docs.py"), "--fast", "--update", str(copy)],
                         capture_output=True, text=True, cwd=REPO)
    assert upd.returncode == 0 and "updated" in upd.stdout, upd.stdout + upd.stderr
    assert copy.read_text(encoding="utf-8") == page.read_text(encoding="utf-8")


def test_table_without_marker_fails(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# t\n\n| a | b |\n|---|---|\n| x | 0.5 |\n", encoding="utf-8")
    out = io.StringIO()
    assert check_docs.check([page], fast=True, out=out) == 1
    assert "without a" in out.getvalue()
    # names in code spans are not numbers
    page.write_text("# t\n\n| a | b |\n|---|---|\n| x | `--resize 616x184` |\n", encoding="utf-8")
    assert check_docs.check([page], fast=True, out=io.StringIO()) == 0


def test_tolerance_is_applied(tmp_path):
    doc = check_docs.parse_tables("| a | b |\n|---|---|\n| x | 0.52 |\n")[0]
    out = check_docs.parse_tables("| a | b |\n|---|---|\n| x | 0.50 |\n")[0]
    assert check_docs.compare(doc, out)  # exact by default
    doc.rtol = 0.05
    assert not check_docs.compare(doc, out)
    doc.rtol = 0.03
    assert check_docs.compare(doc, out)
    other_text = check_docs.parse_tables("| a | b |\n|---|---|\n| y | 0.52 |\n")[0]
    assert check_docs.compare(doc, other_text)  # the text around the numbers must match


def test_expensive_table_is_listed_not_run_and_its_script_must_exist(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# t\n\n<!-- produced-by: python scripts/bench_vo.py --vs-colmap [expensive, rtol=0.5] -->\n"
                    "| a | b |\n|---|---|\n| x | 0.5 |\n", encoding="utf-8")
    out = io.StringIO()
    assert check_docs.check([page], fast=True, out=out) == 0
    assert "skip" in out.getvalue() and "not rerun in --fast" in out.getvalue()
    page.write_text("# t\n\n<!-- produced-by: python scripts/no_such_script.py [expensive] -->\n"
                    "| a | b |\n|---|---|\n| x | 0.5 |\n", encoding="utf-8")
    out = io.StringIO()
    assert check_docs.check([page], fast=True, out=out) == 1
    assert "does not exist" in out.getvalue()
