"""No history words in the user-facing text and the code: the README, docs/ (except the experiments
log, docs/experiments.md), and the packages' and scripts' source say what is, not when or in which
piece of work it came (`grep -riwE "session|issue [0-9]+"` finds nothing)."""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = ["README.md", "docs", "stvo", "stvo_map", "viewers", "scripts"]
EXEMPT = {REPO / "docs" / "experiments.md"}
# grep -w semantics: the word "session" (not "sessions"), "issue" followed by a number
HISTORY = re.compile(r"(?<![\w])(session|issue [0-9]+)(?![\w])", re.IGNORECASE)
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".txt", ".sh", ".toml", ".cfg", ".json", ".html", ".js", ".css", ""}


def _files():
    for root in ROOTS:
        p = REPO / root
        if p.is_file():
            yield p
            continue
        for f in sorted(p.rglob("*")):
            if f.is_file() and f.suffix in TEXT_SUFFIXES and "__pycache__" not in f.parts and f not in EXEMPT:
                yield f


def test_no_history_words():
    hits = []
    for f in _files():
        try:
            text = f.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            m = HISTORY.search(line)
            if m:
                hits.append(f"{f.relative_to(REPO)}:{n}: {m.group(0)!r}: {line.strip()[:120]}")
    assert not hits, "history words (state facts or move the history to docs/experiments.md):\n" + "\n".join(hits)


def test_pattern_matches_as_grep_does():
    assert HISTORY.search("measured in session 15")
    assert HISTORY.search("the session-15 table")
    assert HISTORY.search("Issue 12 asks")
    assert not HISTORY.search("sessions of training")
    assert not HISTORY.search("an issue with it")
