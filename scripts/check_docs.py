#!/usr/bin/env python
"""Check that every number-bearing table of README.md and docs/*.md names the command that produced
it, and rerun those commands to compare the numbers.

A table is *number-bearing* when a body cell holds a number outside backticks (code spans such as
`stvo/vo/presets/*.yaml` or `--resize 616x184` are names, not results; so are digits glued to a name
before them, as in SE3 or V2). Each such table must have a
marker comment on the line above it (blank lines between are allowed):

    <!-- produced-by: COMMAND [cheap] -->
    <!-- produced-by: COMMAND [expensive, rtol=0.05, atol=0.001] -->

``COMMAND`` runs from the repository root (``.venv/bin/python`` for ``python``, ``stvo-map`` through
the same interpreter) and prints the table in markdown. ``cheap`` commands take well under a minute
on one core and are rerun by ``--fast``; ``expensive`` ones (benchmarks over real sequences) only by
a full check. The tolerance is per table: a number ``d`` in the doc and ``o`` in the output agree when
``|d - o| <= atol + rtol * |o|`` (default 0 and 0: the printed digits must be equal; a measured
table states its own, e.g. for timings). The output's table is the one whose header equals the doc
table's header (else its first table); rows are matched in order, the cells' text with the numbers
taken out must be equal, and every number within the tolerance.

docs/experiments.md is the log of experiments (each entry with its command); it is not checked.

Usage (from the repository root):
    .venv/bin/python scripts/check_docs.py --fast          # markers everywhere, cheap tables rerun
    .venv/bin/python scripts/check_docs.py                 # all tables rerun (hours: benchmarks)
    .venv/bin/python scripts/check_docs.py --list          # each table and its command
    .venv/bin/python scripts/check_docs.py --fast docs/vo.md   # only these files
    .venv/bin/python scripts/check_docs.py --fast --update     # rewrite the cheap tables that differ
Exit status: 0 when every check passed, 1 when one failed (each failure printed on one line).
"""
from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# The pages checked: the README and the reference pages (the experiments log is history, not reference).
EXCLUDED = {"experiments.md"}
MARKER = re.compile(r"^\s*<!--\s*produced-by:\s*(?P<cmd>.+?)\s*\[(?P<opts>[^\]]*)\]\s*-->\s*$")
# A number: digits not glued to a name before them ("SE3", "V2", "fb_alpha1" are names; "616x184" holds
# one number, 616, and the "x184" of the same cell stays text, compared exactly).
NUMBER = re.compile(r"(?<![A-Za-z_\d.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
CODE_SPAN = re.compile(r"`[^`]*`")
# Wall-clock limit of one cheap command (the cheap ones take seconds; this catches a hung one).
CHEAP_TIMEOUT_S = 120
# A full check's limit per expensive command (the KITTI / TartanAir benchmarks take tens of minutes).
EXPENSIVE_TIMEOUT_S = 6 * 3600


@dataclass
class Table:
    """One markdown table of a page: its header cells, body rows, and the marker above it."""

    path: Path
    line: int  # 1-based line of the header row
    header: list[str]
    rows: list[list[str]]
    command: str | None = None
    cheap: bool = False
    rtol: float = 0.0
    atol: float = 0.0
    marker_error: str | None = None
    extra: dict = field(default_factory=dict)

    @property
    def where(self) -> str:
        try:
            rel = self.path.resolve().relative_to(REPO)
        except ValueError:
            rel = self.path
        return f"{rel}:{self.line}"


def split_row(line: str) -> list[str]:
    """The cells of a markdown table row (escaped pipes ``\\|`` stay inside a cell)."""
    body = line.strip()
    if body.startswith("|"):
        body = body[1:]
    if body.endswith("|") and not body.endswith("\\|"):
        body = body[:-1]
    cells = re.split(r"(?<!\\)\|", body)
    return [c.strip() for c in cells]


def is_rule(line: str) -> bool:
    return bool(re.fullmatch(r"\s*\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?\s*", line))


def parse_tables(text: str, path: Path = Path("<output>")) -> list[Table]:
    """Every markdown table in ``text`` (a header row, a rule row, body rows), with its marker."""
    lines = text.splitlines()
    tables = []
    i = 0
    while i < len(lines) - 1:
        if lines[i].lstrip().startswith("|") and is_rule(lines[i + 1]):
            header = split_row(lines[i])
            j = i + 2
            rows = []
            while j < len(lines) and lines[j].lstrip().startswith("|"):
                rows.append(split_row(lines[j]))
                j += 1
            t = Table(path, i + 1, header, rows)
            k = i - 1
            while k >= 0 and not lines[k].strip():
                k -= 1
            if k >= 0 and "produced-by" in lines[k]:
                m = MARKER.match(lines[k])
                if not m:
                    t.marker_error = f"malformed marker {lines[k].strip()!r}"
                else:
                    t.command = m.group("cmd")
                    for opt in (o.strip() for o in m.group("opts").split(",")):
                        if opt in ("cheap", "expensive"):
                            t.cheap = opt == "cheap"
                        elif opt.startswith("rtol="):
                            t.rtol = float(opt[5:])
                        elif opt.startswith("atol="):
                            t.atol = float(opt[5:])
                        elif opt:
                            t.marker_error = f"unknown marker option {opt!r}"
                    if not any(o.strip() in ("cheap", "expensive") for o in m.group("opts").split(",")):
                        t.marker_error = "marker must say [cheap] or [expensive]"
            tables.append(t)
            i = j
        else:
            i += 1
    return tables


def number_bearing(t: Table) -> bool:
    return any(NUMBER.search(CODE_SPAN.sub("", c)) for row in t.rows for c in row)


def numbers_and_text(cell: str) -> tuple[list[float], str]:
    """The numbers of a cell (outside code spans) and its text with each number replaced by '#'."""
    spans = CODE_SPAN.findall(cell)
    rest = CODE_SPAN.sub("\0", cell)
    nums = [float(x) for x in NUMBER.findall(rest)]
    text = NUMBER.sub("#", rest)
    for s in spans:
        text = text.replace("\0", s, 1)
    return nums, " ".join(text.split())


def compare(doc: Table, out: Table) -> list[str]:
    """The differences between a doc table and the command's table (empty when they agree)."""
    errs = []
    if len(doc.rows) != len(out.rows):
        return [f"{len(doc.rows)} rows in the doc, {len(out.rows)} in the output"]
    for r, (drow, orow) in enumerate(zip(doc.rows, out.rows), 1):
        if len(drow) != len(orow):
            errs.append(f"row {r}: {len(drow)} cells in the doc, {len(orow)} in the output")
            continue
        for c, (dcell, ocell) in enumerate(zip(drow, orow)):
            dn, dt = numbers_and_text(dcell)
            on, ot = numbers_and_text(ocell)
            col = doc.header[c] if c < len(doc.header) else str(c)
            if dt != ot or len(dn) != len(on):
                errs.append(f"row {r} '{col}': doc {dcell!r}, output {ocell!r}")
                continue
            for d, o in zip(dn, on):
                if abs(d - o) > doc.atol + doc.rtol * abs(o):
                    errs.append(f"row {r} '{col}': doc {d:g}, output {o:g} (rtol {doc.rtol:g}, atol {doc.atol:g})")
    return errs


def shell_command(cmd: str) -> list[str]:
    """``cmd`` as an argument list: ``python`` is this interpreter, ``stvo-map`` its CLI module."""
    argv = shlex.split(cmd)
    if argv and argv[0] in ("python", ".venv/bin/python", "python3"):
        argv[0] = sys.executable
    elif argv and argv[0] == "stvo-map":
        argv = [sys.executable, "-m", "stvo_map.cli"] + argv[1:]
    return argv


def run_command(cmd: str, timeout_s: float, cache: dict[str, tuple[int, str]]) -> tuple[int, str]:
    if cmd not in cache:
        env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
        try:
            p = subprocess.run(shell_command(cmd), cwd=REPO, env=env, capture_output=True, text=True,
                               timeout=timeout_s)
            cache[cmd] = (p.returncode, p.stdout + ("" if p.returncode == 0 else p.stderr[-2000:]))
        except subprocess.TimeoutExpired:
            cache[cmd] = (124, f"timed out after {timeout_s:.0f} s")
        except OSError as e:
            cache[cmd] = (127, str(e))
    return cache[cmd]


def default_pages() -> list[Path]:
    pages = [REPO / "README.md"] + sorted((REPO / "docs").glob("*.md"))
    return [p for p in pages if p.is_file() and p.name not in EXCLUDED]


def replace_table(page: Path, t: Table, new: Table, text: str) -> None:
    """Write ``page`` with the lines of table ``t`` replaced by the markdown of ``new``."""
    lines = page.read_text(encoding="utf-8").splitlines(keepends=True)
    new_lines = [ln + "\n" for ln in markdown_lines(new, text)]
    start = t.line - 1
    lines[start:start + 2 + len(t.rows)] = new_lines
    page.write_text("".join(lines), encoding="utf-8")


def markdown_lines(t: Table, text: str) -> list[str]:
    """The source lines of table ``t`` as printed in ``text`` (a command's output)."""
    lines = text.splitlines()
    return lines[t.line - 1:t.line + 1 + len(t.rows)]


def check(pages: list[Path], fast: bool, list_only: bool = False, out=sys.stdout, update: bool = False) -> int:
    """Check ``pages``; prints one line per table and per failure. Returns the number of failures.
    With ``update``, a table whose numbers differ is rewritten with the command's table instead
    (bottom-up once the page is checked, so that the line numbers of the tables above stay valid)."""
    failures = 0
    cache: dict[str, tuple[int, str]] = {}
    for page in pages:
        updates = []
        for t in parse_tables(page.read_text(encoding="utf-8"), page):
            if not number_bearing(t) and t.command is None:
                continue
            if t.marker_error:
                print(f"FAIL {t.where}: {t.marker_error}", file=out)
                failures += 1
                continue
            if t.command is None:
                print(f"FAIL {t.where}: a number-bearing table without a '<!-- produced-by: COMMAND [cheap] -->' "
                      f"marker above it", file=out)
                failures += 1
                continue
            kind = "cheap" if t.cheap else "expensive"
            missing = [a for a in shlex.split(t.command) if a.endswith(".py") and not (REPO / a).is_file()]
            if missing:  # an expensive command is not run by --fast, but its script must exist
                print(f"FAIL {t.where}: '{t.command}' names {', '.join(missing)}, which does not exist", file=out)
                failures += 1
                continue
            if list_only:
                print(f"{t.where} [{kind}] {t.command}", file=out)
                continue
            if fast and not t.cheap:
                print(f"skip {t.where} (expensive, not rerun in --fast): {t.command}", file=out)
                continue
            rc, text = run_command(t.command, CHEAP_TIMEOUT_S if t.cheap else EXPENSIVE_TIMEOUT_S, cache)
            if rc != 0:
                print(f"FAIL {t.where}: '{t.command}' exited {rc}: {text.strip().splitlines()[-1:] or ''}", file=out)
                failures += 1
                continue
            produced = parse_tables(text)
            if not produced:
                print(f"FAIL {t.where}: '{t.command}' printed no markdown table", file=out)
                failures += 1
                continue
            same = [p for p in produced if p.header == t.header]
            errs = compare(t, same[0] if same else produced[0])
            if errs and update:
                updates.append((t, same[0] if same else produced[0], text))
                print(f"updated {t.where}: {t.command}", file=out)
            elif errs:
                failures += 1
                for e in errs:
                    print(f"FAIL {t.where}: {e} ('{t.command}')", file=out)
            else:
                print(f"ok   {t.where}: {t.command}", file=out)
        for t, new, text in reversed(updates):
            replace_table(page, t, new, text)
    return failures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="example: .venv/bin/python scripts/check_docs.py --fast")
    ap.add_argument("pages", nargs="*", type=Path, help="pages to check (default: README.md and docs/*.md "
                                                          "except docs/experiments.md)")
    ap.add_argument("--fast", action="store_true", help="rerun only the tables marked cheap")
    ap.add_argument("--list", action="store_true", help="list each number-bearing table and its command")
    ap.add_argument("--update", action="store_true", help="rewrite the tables that differ with their command's "
                                                          "output (after a change of the code they print)")
    args = ap.parse_args(argv)
    pages = args.pages or default_pages()
    for p in pages:
        if not p.is_file():
            print(f"error: {p} not found", file=sys.stderr)
            return 2
    failures = check(pages, fast=args.fast, list_only=args.list, update=args.update)
    if failures:
        print(f"{failures} failure(s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
