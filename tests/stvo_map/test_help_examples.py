"""Every ``stvo-map`` subcommand's ``--help`` shows examples that parse, and the first example of
each works when pasted in the repository root of a fresh clone.

The examples are the lines starting with ``stvo-map `` under ``examples:`` in the subcommand's
epilog (a trailing ``\\`` continues a line). Each is parsed with the real parser (nothing runs).
The first examples are then walked in :data:`CHAIN`, the order a new user pastes them in: every
path an example reads must be a file tracked in the repository or an output of an earlier step,
by the names the writers use (:data:`stvo.data.synthetic.SYNTH_OUTPUT_NAMES`,
:mod:`stvo.io.run_dir`).
"""
from __future__ import annotations

import argparse
import shlex
import subprocess
from pathlib import Path, PurePosixPath

import pytest

from stvo.data.synthetic import SYNTH_OUTPUT_NAMES, VIDEO_CODECS
from stvo.io.run_dir import (ATE_JSON, KEYFRAMES_FILE, KEYFRAMES_VO_FILE, MAP_DIR, MAP_JSON, POINTS_FILE, RUN_JSON,
                             TRAJECTORY_FILE, TRAJECTORY_VO_FILE, mesh_file)
from stvo_map.cli import COMMANDS, build_parser
from stvo_map.commands.args import calib_file_of

REPO_ROOT = Path(__file__).resolve().parents[2]
EXAMPLES_HEADER = "examples:"
PROG = "stvo-map "

# (command module, example index): the order the examples are pasted in. Index 0 of every command
# is in it; synth's second example (a TartanAir-layout folder) is the input of bench's first.
CHAIN = [
    ("synth", 0), ("run", 0), ("global_opt", 0), ("fuse", 0), ("render", 0), ("colmap_check", 0), ("all", 0),
    ("batch", 0), ("demo", 0), ("train", 0), ("synth", 1), ("labels", 0), ("bench", 0),
]

# what stvo-map synth writes (stvo.data.synthetic.write_video / write_tartanair, + synth_config.json)
SYNTH_VIDEO_FILES = ("calib.txt", "groundtruth.txt", "scene_mesh.ply", "synth_config.json")
SYNTH_TARTANAIR_FILES = ("image_left", "depth_left", "pose_left.txt", "times.txt", "calib.txt",
                         "scene_mesh.ply", "synth_config.json")
RUN_FILES = (TRAJECTORY_FILE, KEYFRAMES_FILE, RUN_JSON, TRAJECTORY_VO_FILE, KEYFRAMES_VO_FILE)  # stvo-map run, every run
MAP_FILES = (mesh_file("ply"), POINTS_FILE, MAP_JSON)  # stvo-map fuse, every fuse


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def examples(epilog: str | None) -> list[str]:
    """The ``stvo-map ...`` lines under ``examples:`` of an epilog, continuations joined."""
    if not epilog or EXAMPLES_HEADER not in epilog:
        return []
    text = epilog.split(EXAMPLES_HEADER, 1)[1].replace("\\\n", " ")
    return [" ".join(line.split()) for line in text.splitlines() if line.strip().startswith(PROG)]


PARSER = build_parser()
EXAMPLES = {m: examples(_subparsers(PARSER)[m.replace("_", "-")].epilog) for m in COMMANDS}


def parse(line: str) -> argparse.Namespace:
    return PARSER.parse_args(shlex.split(line)[1:])


def _norm(path: str | Path) -> str:
    return str(PurePosixPath(*Path(path).parts))


def _tracked() -> set[str]:
    """Files tracked in the repository and their folders: what a fresh clone has."""
    files = subprocess.run(["git", "ls-files"], cwd=REPO_ROOT, capture_output=True, text=True, check=True).stdout.split()
    out = set(files)
    for f in files:
        out.update(str(p) for p in PurePosixPath(f).parents if str(p) != ".")
    return out


def reads(module: str, a: argparse.Namespace) -> list[str]:
    """The paths an example reads (inputs, calibration, ground truth, weights, run folder files)."""
    paths: list[str | None] = []
    get = lambda name: getattr(a, name, None)  # noqa: E731
    if module in ("run", "all", "batch", "colmap_check"):
        paths += [calib_file_of(a), get("gt"), get("weights"), get("depth_weights")]
    if module in ("run", "all"):
        paths.append(a.input)
    if module == "batch":
        paths += a.inputs
    if module == "fuse":
        paths += [str(Path(a.run_dir) / KEYFRAMES_FILE), a.reference]
    if module == "global_opt":
        paths += [str(Path(a.run_dir) / n) for n in (RUN_JSON, TRAJECTORY_VO_FILE, KEYFRAMES_VO_FILE)]
    if module == "colmap_check":
        paths.append(a.input)
        if a.run_dir:
            paths += [str(Path(a.run_dir) / RUN_JSON), str(Path(a.run_dir) / TRAJECTORY_FILE)]
    if module == "render":
        paths += [str(Path(d) / TRAJECTORY_FILE) for d in [a.run_dir, *(a.compare or [])] if d]
        paths.append(a.map_dir)
    if module == "synth":
        paths.append(a.textures)
    if module == "demo":
        paths.append(a.weights)
    if module == "train":
        paths.append(a.config)
    if module == "labels":
        paths.append(a.input)
    if module == "bench":
        paths += [a.root, a.weights]
        if a.dataset == "tartanair":  # a trajectory folder: <root>/image_left, or one below it
            paths.append(next((p for p in PRODUCED if Path(p).name == "image_left"
                               and Path(a.root) in Path(p).parents), str(Path(a.root) / "image_left")))
    return [_norm(p) for p in paths if p]


def writes(module: str, a: argparse.Namespace) -> list[str]:
    """The paths an example writes that a later example reads."""
    if module == "synth":
        names = (VIDEO_CODECS[a.codec][1], *SYNTH_VIDEO_FILES) if a.video else SYNTH_TARTANAIR_FILES
        assert set(names) <= SYNTH_OUTPUT_NAMES  # the writers' own list of what they put in --out
        return [str(Path(a.out) / n) for n in names]
    if module in ("run", "all"):
        out = [Path(a.out) / n for n in RUN_FILES] + ([Path(a.out) / ATE_JSON] if a.gt else [])
        if module == "all":
            out += [Path(a.out) / MAP_DIR / n for n in MAP_FILES]
        return [str(p) for p in out]
    if module == "fuse":
        return [str(Path(a.out or Path(a.run_dir) / MAP_DIR) / n) for n in MAP_FILES]
    return []


PRODUCED: set[str] = set()  # filled as CHAIN is walked


@pytest.mark.parametrize("module", COMMANDS)
def test_every_command_has_examples_that_parse(module):
    lines = EXAMPLES[module]
    command = module.replace("_", "-")
    assert lines, f"stvo-map {command} --help shows no '{PROG}...' line under '{EXAMPLES_HEADER}'"
    for line in lines:
        assert line.split()[1] == command, line
        try:
            args = parse(line)
        except SystemExit as e:  # argparse's error: the example does not parse
            pytest.fail(f"example does not parse (exit {e.code}): {line}")
        assert args.command == command and callable(args.func), line


def test_first_examples_run_in_order_from_a_fresh_clone():
    assert {m for m, i in CHAIN if i == 0} == set(COMMANDS), "CHAIN must hold every command's first example"
    have = _tracked()
    PRODUCED.clear()
    for module, index in CHAIN:
        line = EXAMPLES[module][index]
        args = parse(line)
        missing = [p for p in reads(module, args) if p not in have and p not in PRODUCED]
        assert not missing, f"{line}: reads {missing}, neither in the repository nor written by an earlier example"
        for p in writes(module, args):
            PRODUCED.update([_norm(p), *(_norm(q) for q in Path(p).parents if str(q) != ".")])


def test_examples_reader_joins_continuations():
    epilog = "text\nexamples:\n  stvo-map run a.mp4 --out o \\\n      --gt g.txt\n  not an example\n  stvo-map fuse o\n"
    assert examples(epilog) == ["stvo-map run a.mp4 --out o --gt g.txt", "stvo-map fuse o"]
    assert examples("no examples here") == []
