"""The option groups shared by run, fuse and all: one definition, and `all` passes them on intact."""
from __future__ import annotations

import argparse

from stvo_map.cli import build_parser

VO_ARGV = ["--intrinsics", "500,500,319.5,239.5", "--matcher", "dis", "--preset", "kitti", "--set", "warmup=9",
           "--set", "dis.preset=fast", "--stride", "2", "--resize", "320x240", "--device", "cpu",
           "--max-frames", "40", "--gt", "gt.txt", "--weights", "w.pth", "--order", "retrieval"]


def _options(sub: str) -> dict[str, argparse.Action]:
    p = build_parser(only=sub.replace("-", "_"))
    sp = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[sub]
    return {s: a for a in sp._actions for s in a.option_strings}


def test_all_defines_run_options_as_run_does():
    run, all_ = _options("run"), _options("all")
    shared = [f for f in run if f in all_ and f not in ("-h", "--help")]
    assert {"--calib", "--intrinsics", "--matcher", "--weights", "--preset", "--set", "--stride", "--resize",
            "--device", "--max-frames", "--gt", "--rerun", "--quiet"} <= set(shared)
    for f in shared:
        a, b = run[f], all_[f]
        # same flag, each command says what it does (`all`'s monocular prior is fuse's: the map's, and the SAM's
        # with --matcher stvo)
        if f in ("--out", "--quiet", "--rerun", "--depth-prior"):
            assert (a.default, type(a)) == (b.default, type(b)), f
            continue
        assert (a.default, a.choices, a.type, a.metavar, a.help, type(a)) == \
            (b.default, b.choices, b.type, b.metavar, b.help, type(b)), f
    fuse = _options("fuse")
    assert fuse["--rerun"].metavar == run["--rerun"].metavar == all_["--rerun"].metavar == "FILE.rrd"


def test_all_forwards_every_vo_option_to_run():
    from stvo_map.commands.args import forward_argv

    a = build_parser(only="all").parse_args(["all", "in.mp4", "--out", "o", *VO_ARGV])
    argv = ["run", "in.mp4", "--out", "o", *forward_argv(a, a.run_actions)]
    r = build_parser(only="run").parse_args(argv)
    for act in a.run_actions:
        assert getattr(r, act.dest) == getattr(a, act.dest), act.dest
    # defaults are left out and still arrive as defaults
    a = build_parser(only="all").parse_args(["all", "in.mp4", "--out", "o"])
    assert forward_argv(a, a.run_actions) == []
    r = build_parser(only="run").parse_args(["run", "in.mp4", "--out", "o"])
    assert all(getattr(r, act.dest) == getattr(a, act.dest) for act in a.run_actions)
