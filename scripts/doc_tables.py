#!/usr/bin/env python
"""Print the reference tables of docs/ that are read from the code (markdown on stdout).

The tables in docs/ that state the code's own values (presets, parameters, benchmark protocols)
are produced by this script, so that ``scripts/check_docs.py`` can rerun it and compare: a value
changed in the code and not in the docs (or the other way round) makes the check fail.

Usage (from the repository root):
    .venv/bin/python scripts/doc_tables.py presets          # per-preset values (stvo/vo/presets/*.yaml)
    .venv/bin/python scripts/doc_tables.py params dense     # VOConfig's fields: default and meaning
    .venv/bin/python scripts/doc_tables.py params sparse    # SparseConfig (also: refine, dis, stvo)
    .venv/bin/python scripts/doc_tables.py params mvs       # MVSConfig (also: fusion, calib)
    .venv/bin/python scripts/doc_tables.py protocols        # stvo-map bench's per-dataset protocols
    .venv/bin/python scripts/doc_tables.py dav2             # the Depth Anything V2 checkpoints
    .venv/bin/python scripts/doc_tables.py synthetic-vo     # the presets' ATE on the synthetic room
    .venv/bin/python scripts/doc_tables.py train-modules    # stvo/train/ modules with TrainConfig's defaults
    .venv/bin/python scripts/doc_tables.py train-recipe     # configs/train/cpu.yaml next to paper.yaml (DROID)
    .venv/bin/python scripts/doc_tables.py train-real       # configs/train/real.yaml's real sequences and split
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stvo.errors import InputError  # noqa: E402

# The attribute of VOConfig that holds each `params` section of the VO (None: VOConfig's own fields;
# the fields are described by the comment above each field in the module that defines the class) ...
SECTIONS = {"dense": None, "sparse": "sparse", "refine": "refine", "dis": "dis", "stvo": "stvo"}
# ... and the mapping's settings (described by the "Attributes:" section of their docstrings).
MAP_SECTIONS = {"mvs": ("stvo_map.mvs.config", "MVSConfig"), "fusion": ("stvo_map.fusion.tsdf", "FusionConfig"),
                "calib": ("stvo_map.calib.self_calib", "SelfCalibConfig")}
# Columns of the presets table: (header, dotted VOConfig field).
PRESET_COLUMNS = [("frontend", "frontend"), ("filter", "filter_thresh"), ("warmup", "warmup"),
                  ("keyframe", "keyframe_thresh"), ("frontend dist.", "frontend_thresh"), ("window", "frontend_window"),
                  ("beta", "beta"), ("final BA updates", "final_ba_updates"), ("track refinement", "refine.enabled"),
                  ("unique inactive", "unique_inactive"), ("reuse tracked flow", "dis.reuse_tracked_flow"),
                  ("motion filter", "stvo.motion")]


# The end of a comment's first sentence (not the full stop of "e.g." or "i.e.").
SENTENCE_END = re.compile(r"(?<!e\.g)(?<!i\.e)\.\s")


def fmt(v) -> str:
    """A value as a table cell: floats in the shortest form that round-trips (`%g`, 6 digits)."""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).replace("|", "\\|")


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def presets_table() -> str:
    from stvo.vo.config import PRESET_NAMES, load_preset

    rows = []
    for name in PRESET_NAMES:
        cfg = load_preset(name)
        row = [f"`{name}`"]
        for _, dotted in PRESET_COLUMNS:
            v = cfg
            for part in dotted.split("."):
                v = getattr(v, part)
            row.append(fmt(v))
        rows.append(row)
    return table(["preset"] + [h for h, _ in PRESET_COLUMNS], rows)


def _field_comments(config_class: type) -> dict[str, str]:
    """The first sentence of the comment block above each field of the dataclass ``config_class``
    and of its dataclass bases, each in the source file of the module that defines it (a field
    right after another without a comment of its own shares its comment: "as above")."""
    out: dict[str, str] = {}
    for klass in reversed(config_class.__mro__):
        if dataclasses.is_dataclass(klass):
            out.update(_class_field_comments(klass))
    return out


def _class_field_comments(klass: type) -> dict[str, str]:
    """:func:`_field_comments` of the fields ``klass`` itself defines."""
    src = Path(inspect.getsourcefile(klass)).read_text().splitlines()
    tree = ast.parse("\n".join(src))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == klass.__name__)
    out: dict[str, str] = {}
    for node in cls.body:
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        i = node.lineno - 2  # the line above the field (0-based)
        block: list[str] = []
        while i >= 0 and src[i].strip().startswith("#"):
            text = src[i].strip().lstrip("#").strip()
            if text.startswith("---"):  # a section rule, not a comment
                break
            block.insert(0, text)
            i -= 1
        text = " ".join(block)
        if not text:
            out[node.target.id] = "as above"
            continue
        end = SENTENCE_END.search(text)
        out[node.target.id] = text if end is None else text[:end.start() + 1]
    return out


def _docstring_attributes(cls) -> dict[str, str]:
    """``name: text`` of the "Attributes:" section of a class docstring (``a, b: text`` names two;
    indented continuation lines are joined)."""
    doc = (cls.__doc__ or "").splitlines()
    out: dict[str, str] = {}
    names: list[str] = []
    inside = False
    for line in doc:
        s = line.strip()
        if s == "Attributes:":
            inside = True
            continue
        if not inside or not s:
            continue
        indent = len(line) - len(line.lstrip())
        if indent <= 8 and ":" in s and all(n.strip().isidentifier() for n in s.split(":", 1)[0].split(",")):
            names = [n.strip() for n in s.split(":", 1)[0].split(",")]
            for n in names:
                out[n] = s.split(":", 1)[1].strip()
        elif names:
            for n in names:
                out[n] += " " + s
    return out


def map_params_table(section: str) -> str:
    import importlib

    module, class_name = MAP_SECTIONS[section]
    cls = getattr(importlib.import_module(module), class_name)
    obj = cls()
    described = _docstring_attributes(cls)
    rows = [[f"`{f.name}`", fmt(getattr(obj, f.name)), described.get(f.name, "").replace("|", "\\|")]
            for f in dataclasses.fields(obj)]
    return table(["field", "default", "what it does"], rows)


def params_table(section: str) -> str:
    from stvo.vo.config import VOConfig

    if section in MAP_SECTIONS:
        return map_params_table(section)
    if section not in SECTIONS:
        raise InputError(f"unknown section '{section}' (choose from {', '.join(list(SECTIONS) + list(MAP_SECTIONS))})")
    attr = SECTIONS[section]
    obj = VOConfig() if attr is None else getattr(VOConfig(), attr)
    comments = _field_comments(type(obj))
    rows = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            continue  # a nested section has its own table
        key = f.name if attr is None else f"{attr}.{f.name}"
        if f.name == "weights":
            v = "checkpoints/stvo.pth"  # the default resolves to an absolute path of this clone
        rows.append([f"`{key}`", fmt(v), comments.get(f.name, "").replace("|", "\\|")])
    return table(["key", "default", "what it does"], rows)


def protocols_table() -> str:
    from stvo_map.bench.protocols import DROID_AREA, PROTOCOLS

    rows = []
    for name, p in PROTOCOLS.items():
        if p.resize is None:
            size = "native"
        elif isinstance(p.resize, int):
            size = f"area {p.resize}" + (" (384x512)" if p.resize == DROID_AREA else "")
        else:
            size = f"{p.resize[0]}x{p.resize[1]}"
        seqs = " ".join(label for label, _ in p.sequences) or "every trajectory found"
        rows.append([name, size, str(p.stride), p.preset, "Sim(3)" if not p.scale_known else "SE(3)",
                     "yes" if p.kitti_metrics else "no", seqs, p.origin.replace("|", "\\|")])
    return table(["dataset", "frames resized to", "stride", "preset", "alignment", "KITTI drift", "sequences",
                  "origin"], rows)


# The synthetic benchmark: the generator's handheld room at the tests' size (tests/vo use the same
# 120 frames of 240x320), through the presets of each frontend; the VO runs on the CPU, one thread.
SYNTH_FRAMES, SYNTH_HEIGHT, SYNTH_WIDTH = 120, 240, 320
SYNTH_PRESETS = ("sparse", "default")  # the sparse frontend; the dense one (dis) with the track refinement


def synthetic_vo_table() -> str:
    """ATE of the VO's presets on the synthetic handheld room (Sim(3)-aligned, against the
    generator's exact poses), with the frames posed and the keyframes."""
    import numpy as np
    import torch

    from stvo.data.frame import Frame
    from stvo.data.synthetic import SynthConfig, render_sequence
    from stvo.eval.ate import ate
    from stvo.vo.config import preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.factory import make_odometry

    torch.set_num_threads(1)
    seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=SYNTH_FRAMES,
                                      height=SYNTH_HEIGHT, width=SYNTH_WIDTH, seed=0))
    K = np.asarray(seq.intrinsics, dtype=np.float64)
    path = float(np.linalg.norm(np.diff(seq.T_wc[:, :3, 3], axis=0), axis=1).sum())
    rows = []
    for name in SYNTH_PRESETS:
        torch.manual_seed(0)
        cfg = preset(name)
        matcher = None if cfg.frontend == "sparse" else DISMatcher(cfg.dis)
        vo = make_odometry(cfg, matcher, "cpu", intrinsics=K)
        for k, (ts, im) in enumerate(zip(seq.timestamps, seq.images)):
            vo.track(Frame(float(ts), im, K, index=k, source_index=k))
        res = vo.finish()
        r = ate(res.timestamps, res.T_wc, seq.timestamps, seq.T_wc, align="sim3")
        refine = "on" if (cfg.frontend == "dense" and cfg.refine.enabled) else "off"
        rows.append([f"`{name}`", cfg.frontend, refine, f"{r.n_matched}/{len(seq.images)}",
                     str(len(res.keyframes.frame_index)), f"{1000 * r.rmse:.2f}", f"{100 * r.rmse / path:.3f}"])
    return table(["preset", "frontend", "track refinement", "frames posed", "keyframes", "ATE [mm]",
                  "ATE [% of path]"], rows)


# Licences of the official Depth Anything V2 checkpoints (the release's README: Small is Apache-2.0,
# Base and Large CC-BY-NC-4.0).
DAV2_LICENCES = {"vits": "Apache-2.0", "vitb": "CC-BY-NC-4.0", "vitl": "CC-BY-NC-4.0"}


def dav2_table() -> str:
    """The Depth Anything V2 checkpoints this project loads, with the parameter count of each model
    as built here (on torch's meta device: shapes only, no memory), which the official files match."""
    import torch

    from stvo.net.depth_anything import ENCODERS, WEIGHTS_FILES, DepthAnythingV2

    rows = []
    for e in ENCODERS:
        with torch.device("meta"):
            sd = DepthAnythingV2(e).state_dict()
        n = sum(v.numel() for v in sd.values())
        label = f"`{e}`" + (" (default, the paper's)" if e == "vits" else "")
        rows.append([label, f"`{WEIGHTS_FILES[e]}`", DAV2_LICENCES[e], f"{n:,} ({len(sd)} tensors)"])
    return table(["`--depth-encoder`", "file (Depth Anything V2 release)", "licence", "parameters"], rows)


TRAIN_CONFIGS = REPO / "configs" / "train"
FEATURE_STRIDE = 8  # DROID: features at 1/8 of the image resolution
CORR_LEVELS = 4  # DROID: correlation pyramid levels (each halves the feature map)


def train_modules_table() -> str:
    """The modules of stvo/train/ and their job, with the defaults of TrainConfig (DROID's recipe)."""
    from stvo.train.config import TrainConfig

    c = TrainConfig()
    d, o = c.data, c.optim
    rows = [
        ["`config.py`", "typed config (sections `data`, `model`, `optim`, `run`); unknown keys exit 2 with one line"],
        ["`scenes.py`", "TartanAir-layout scenes (`image_left/`, `depth_left/`, `pose_left.txt`) in memory, with the "
                        "frame graph (mean ground-truth induced flow between all frame pairs, cached per scene)"],
        ["`synthetic_scenes.py`", "synthetic training / validation scenes from `stvo.data.synthetic`, seeded per split "
                                  "(rooms and corridors, procedural textures, four motion kinds, exposure variation, "
                                  "sensor noise, motion blur)"],
        ["`clips.py`", f"a clip per step: frames chained along the frame graph, edges (co-visibility or "
                       f"`abs(i - j) <= {d.edge_radius}`), augmentation, scale normalisation, DROID's initial state"],
        ["`augment.py`", f"DROID's augmentation: colour jitter ({fmt(d.jitter)} / {fmt(d.jitter)} / {fmt(d.jitter)}, "
                         f"hue {fmt(round(d.hue * 3.141592653589793, 2))}/pi), grayscale p = {fmt(d.grayscale_prob)}, "
                         f"random scale then crop"],
        ["`losses.py`", f"`{fmt(o.w_pose)} * geodesic + {fmt(o.w_residual)} * residual + {fmt(o.w_flow)} * flow`, "
                        f"step weights `{fmt(o.gamma)} ** (n - k - 1)`; the flow targets masked where depth is missing "
                        f"and, with `data.occlusion_tol` (default {fmt(d.occlusion_tol)}), where the target frame's "
                        f"own depth hides the pixel"],
        ["`trainer.py`", f"AdamW + OneCycle (pct_start {fmt(o.pct_start)}, linear) + gradient clip {fmt(o.clip)}; "
                         f"checkpoints; CSV / TensorBoard logs; validation; DDP"],
        ["`validate.py`", "held-out clips: flow EPE and Sim(3) ATE of the unrolled forward"],
    ]
    return table(["module", "job"], rows)


def train_recipe_table() -> str:
    """configs/train/cpu.yaml's choices next to DROID's (configs/train/paper.yaml), and why."""
    from stvo.train.config import load_config

    p, c = load_config(TRAIN_CONFIGS / "paper.yaml"), load_config(TRAIN_CONFIGS / "cpu.yaml")
    ph, pw = p.data.image_size
    ch, cw = c.data.image_size
    fh, fw = ch // FEATURE_STRIDE, cw // FEATURE_STRIDE
    top = 2 ** (CORR_LEVELS - 1)
    ref = c.optim.pixel_loss_ref_width
    iters = f"{c.model.iters}, all back-propagated" if not c.model.no_grad_iters else \
        f"{c.model.iters}, the first {c.model.no_grad_iters} without gradients"
    prec = "bfloat16 autocast of the encoders and the update operator; BA, geometry and losses in float32" \
        if c.optim.amp_cpu else "float32"
    sh, sw = c.data.synthetic_size
    rows = [
        ["crop", f"{ph}x{pw}", f"{ch}x{cw}",
         f"cost is linear in pixels; {fh}x{fw} features still give the {CORR_LEVELS}-level correlation pyramid a "
         f"{fh // top}x{fw // top} top level"],
        ["clip", f"{p.data.clip_frames} frames, {p.data.max_edges} edges",
         f"{c.data.clip_frames} frames, up to {c.data.max_edges} edges", "cost is linear in edges"],
        ["iterations", str(p.model.iters), iters,
         "cost is linear in back-propagated iterations; truncation is cheaper per iteration but leaves the first "
         "update untrained, and the VO's motion filter uses exactly that update (below)"],
        ["precision", "float32 (fp16 on GPU)" if p.optim.amp else "float32", prec, "see the measurement below"],
        ["flow / residual weights", f"{fmt(p.optim.w_flow)} / {fmt(p.optim.w_residual)} at {pw} px",
         f"x {ref}/{cw} (`pixel_loss_ref_width: {ref}`)" if ref else "as given",
         f"both losses are in pixels and shrink {fmt(pw / cw)}x at "
         f"{f'1/{pw // cw}' if pw % cw == 0 else fmt(cw / pw)} of the width next to the scale-free "
         f"pose loss; the factor keeps DROID's balance"],
        ["data", "TartanAir", f"{c.data.synthetic_scenes} synthetic scenes x {c.data.synthetic_frames} frames at "
                              f"{sh}x{sw} (+ any TartanAir-layout folders)",
         "TartanAir is not on this machine; the real TartanAir P000 stays held out for evaluation"],
    ]
    return table(["choice", "DROID", "CPU recipe", "why"], rows)


# How each kind of real sequence is labelled (stvo.train.real_scenes reads the labels from the datasets).
REAL_KIND_LABELS = {"tartanair": "rendered metric depth + poses",
                    "tum": "Kinect depth re-sampled into the colour camera + KinectFusion poses",
                    "kitti": "poses only"}
# The sequences of configs/train/real.yaml as the reader knows them (frame size, rate) ...
REAL_SEQUENCE_LABELS = {"tartanair_p000": "TartanAir P000 (320x240)", "7scenes_seq00": "7-Scenes clip (640x480, 30 Hz)",
                        "kitti_07": "KITTI 07 (1226x370)", "kitti_06": "KITTI 06"}
# ... and the 7-Scenes clip's depth, which exists for every 5th frame only (stvo/train/real_scenes.py).
SEVEN_SCENES_DEPTH_EVERY = 5
SEVEN_SCENES_HZ = 30


def train_real_table() -> str:
    """configs/train/real.yaml's real sequences: the frames each trains on and validates with."""
    from stvo.train.config import load_config

    cfg = load_config(TRAIN_CONFIGS / "real.yaml")
    rows = []
    k = SEVEN_SCENES_DEPTH_EVERY
    for e in cfg.data.real:
        tr, va = e.get("train"), e.get("val")
        if e["kind"] == "tum":
            trains = (f"the frames with depth among {tr[0]}-{tr[1] - 1} (every {k}th: {(tr[1] - tr[0] + k - 1) // k} "
                      f"frames, {fmt(SEVEN_SCENES_HZ / k)} Hz)")
            val = f"frames {va[0]}-{va[1] - 1} (clips: the {(va[1] - va[0] + k - 1) // k} with depth)"
        else:
            trains = f"frames {tr[0]}-{tr[1] - 1}" if tr else "-"
            val = f"frames {va[0]}-{va[1] - 1}" if va else "-"
        rows.append([REAL_SEQUENCE_LABELS.get(e["name"], f"`{e['name']}`"), trains, val, REAL_KIND_LABELS[e["kind"]]])
    return table(["sequence (`data.real`)", "trains on", "validation (never trained)", "labels"], rows)

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="example: .venv/bin/python scripts/doc_tables.py presets")
    ap.add_argument("table", choices=["presets", "params", "protocols", "dav2", "synthetic-vo",
                                          "train-modules", "train-recipe", "train-real"])
    ap.add_argument("section", nargs="?", default="dense", help="params: " + " | ".join(list(SECTIONS) + list(MAP_SECTIONS)))
    args = ap.parse_args(argv)
    try:
        if args.table == "presets":
            print(presets_table())
        elif args.table == "params":
            print(params_table(args.section))
        elif args.table == "synthetic-vo":
            print(synthetic_vo_table())
        elif args.table == "dav2":
            print(dav2_table())
        elif args.table == "train-modules":
            print(train_modules_table())
        elif args.table == "train-recipe":
            print(train_recipe_table())
        elif args.table == "train-real":
            print(train_real_table())
        else:
            print(protocols_table())
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
