"""A benchmark suite: several benchmarks (dataset, root, sequences) in one ``stvo-map bench --suite``.

A lab that benchmarks every sequence of KITTI, TUM and TartanAir writes them in one YAML file and
runs them as one command: in one process one after another, or with ``--ray`` all their VO runs at
once on one Ray (one start-up, every run packed onto the workers, the longest first). Each
benchmark gets its own tables in ``OUT/<name>/`` (the files of ``stvo-map bench DATASET ROOT``);
``OUT/suite.md`` and ``OUT/suite.json`` gather them.

The file::

    # roots relative to --root DIR, or to this file's folder without it
    benchmarks:
      kitti:                        # name: the output folder OUT/kitti/
        dataset: kitti              # a protocol of stvo-map bench (stvo_map.bench.protocols)
        root: kitti                 # the benchmark's root folder, in its own layout
        sequences: ["06", "07"]     # optional: the protocol's list by default
      tartanair:
        dataset: tartanair
        root: tartanair

The command line's options (``--matcher``, ``--runs``, ``--max-frames``, ``--set`` ...) apply to
every benchmark of the suite.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from stvo.errors import InputError
from stvo_map.bench.protocols import DATASETS

SUITE_KEYS = ("dataset", "root", "sequences")
# A benchmark's name is its output folder: letters, digits, '.', '_' and '-' (no path separators).
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class SuiteEntry:
    """One benchmark of a suite: its name (output folder), protocol, root and sequences (None:
    the protocol's)."""

    name: str
    dataset: str
    root: Path
    sequences: tuple[str, ...] | None = None


def load_suite(path: str | Path, root: str | Path | None = None) -> list[SuiteEntry]:
    """The benchmarks of the suite file ``path``, their roots resolved against ``root`` (``--root``)
    or, without it, the file's folder (an absolute root in the file stays as it is).

    Raises:
        InputError: the file is missing or not valid YAML, a benchmark lacks a dataset or root,
            names an unknown dataset or key, or two benchmarks have the same name.
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"suite file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputError(f"suite {path}: not valid YAML ({str(e).splitlines()[0]})") from None
    benches = data.get("benchmarks") if isinstance(data, dict) else None
    if not isinstance(benches, dict) or not benches:
        raise InputError(f"suite {path}: expected a 'benchmarks:' mapping of name -> dataset, root, sequences")
    base = Path(root) if root is not None else path.parent
    out = []
    for name, spec in benches.items():
        name = str(name)
        if not NAME_PATTERN.match(name):
            raise InputError(f"suite {path}: benchmark name '{name}' is not a folder name (letters, digits, . _ -)")
        if not isinstance(spec, dict):
            raise InputError(f"suite {path}: benchmark {name}: expected dataset, root and sequences")
        unknown = sorted(set(map(str, spec)) - set(SUITE_KEYS))
        if unknown:
            raise InputError(f"suite {path}: benchmark {name}: unknown key(s) {', '.join(unknown)} "
                             f"(known: {', '.join(SUITE_KEYS)})")
        dataset, where = spec.get("dataset"), spec.get("root")
        if dataset not in DATASETS:
            raise InputError(f"suite {path}: benchmark {name}: dataset {dataset!r} is not one of {', '.join(DATASETS)}")
        if not where:
            raise InputError(f"suite {path}: benchmark {name}: no root")
        seqs = spec.get("sequences")
        if seqs is not None and (not isinstance(seqs, list) or not seqs):
            raise InputError(f"suite {path}: benchmark {name}: sequences must be a list of names")
        out.append(SuiteEntry(name, str(dataset), base / str(where),
                              None if seqs is None else tuple(str(s) for s in seqs)))
    return out


def suite_markdown(names: list[str], markdowns: list[str]) -> str:
    """``suite.md``: each benchmark's tables (its ``bench.md``) under its name."""
    parts = []
    for name, md in zip(names, markdowns):
        parts += [f"<!-- {name}: {name}/bench.md -->", md]
    return "\n".join(parts)
