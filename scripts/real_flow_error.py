"""Flow error of the matchers against the depth + pose flow on the real validation frames.

Where the VO's ``stvo`` matcher loses to ``dis`` is first a question of the measurements each gives
the BA. For every validation range of the config's ``data.real`` with depth (TartanAir, the Kinect
clip), frame pairs about one keyframe apart (``--gap-s`` seconds, the frames with depth) are
brought to the VO's working size; the ground-truth flow of the 1/8 grid comes from the depth and
poses (:func:`stvo.geom.projective.reproject`, cells with depth that land inside the frame). Per
pair, in 1/8 grid pixels:

* ``dis``: the dis matcher's targets (its edge measurements, the flow tracked through the frames
  between as the VO's motion filter tracks it) and their error weighted by its weights;
* per STVO checkpoint, one update of the network on a new edge (no BA) started at the ground
  truth (how far the update moves away from the right answer), at the DIS flow (the warm start,
  ``stvo.warm_start: dis``) and at zero flow (DROID: a new keyframe at the previous pose), and four
  updates from zero flow each looking up at the last targets; the error unweighted and weighted by
  the network's weights (mean of the two components), and the correlation of weight and error
  of the update from the truth (negative: the weights pick the better cells).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/real_flow_error.py --weights shipped=checkpoints/stvo.pth
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# Frame rates of the sequence kinds (TartanAir's nominal 10 Hz, the Kinect's 30 Hz).
KIND_FPS = {"tartanair": 10.0, "tum": 30.0}
# Updates from zero flow of the "zero flow x4" row (DROID's iters1 per new keyframe).
ITERATED_UPDATES = 4


def _pairs(ids: np.ndarray, gap_frames: float, n_pairs: int) -> list[tuple[int, int]]:
    """Pairs ``(a, b)`` of scene indices, ``b`` the first frame at least ``gap_frames`` source frames
    after ``a``, the ``a`` spread evenly over the range."""
    out = []
    for a in range(len(ids)):
        later = np.nonzero(ids - ids[a] >= gap_frames)[0]
        if later.size:
            out.append((a, int(later[0])))
    if len(out) <= n_pairs:
        return out
    pick = np.linspace(0, len(out) - 1, n_pairs).round().astype(int)
    return [out[k] for k in pick]


def measure(config: str, weights: list[tuple[str, str]], size: str = "160x120", gap_s: float = 0.3,
            n_pairs: int = 12, log=print) -> dict:
    """``{sequence: {row: mean value}}`` (1/8 grid pixels; ``*_corr``: correlation)."""
    import cv2
    import torch
    import yaml

    from stvo.geom import lie
    from stvo.geom.projective import FEATURE_DOWNSAMPLE, coords_grid, downsample_intrinsics, reproject, scale_intrinsics
    from stvo.train.config import DataConfig
    from stvo.train.real_scenes import load_real_scene, parse_entries
    from stvo.vo.config import STVOMatcherConfig
    from stvo.vo.matchers.stvo import STVOMatcher

    torch.set_num_threads(1)
    raw = (yaml.safe_load(Path(config).read_text()) or {}).get("data", {})
    entries = [e for e in parse_entries(raw.get("real", []), raw.get("real_root", DataConfig().real_root))
               if e.val and e.kind in KIND_FPS]
    w, h = (int(v) for v in size.lower().split("x"))
    f = FEATURE_DOWNSAMPLE
    hh, ww = h // f, w // f
    nets = {label: STVOMatcher(STVOMatcherConfig(weights=path, warm_start="dis")) for label, path in weights}
    res: dict = {}
    for e in entries:
        sc = load_real_scene(e, "val", (h, w))
        K = scale_intrinsics(np.asarray(sc.intrinsics, np.float64), w / sc.images.shape[2], h / sc.images.shape[1])
        K8 = torch.tensor(downsample_intrinsics(K, f), dtype=torch.float32)[None].expand(2, 4).contiguous()
        pairs = _pairs(np.asarray(sc.frame_ids), gap_s * KIND_FPS[e.kind], n_pairs)
        acc: dict[str, list[float]] = {}

        def add(key, err, wt, ins):
            acc.setdefault(key, []).append(float(err[ins].mean()))
            acc.setdefault(key + "_weighted", []).append(float((err * wt)[ins].sum() / wt[ins].sum().clamp(min=1e-12)))

        for a, b in pairs:
            ims = [cv2.resize(sc.images[k], (w, h), interpolation=cv2.INTER_AREA) for k in (a, b)]
            # inverse depth of each cell's working pixel 8u (0: none)
            dep = [cv2.resize(sc.depths[k], (w, h), interpolation=cv2.INTER_NEAREST)[::f, ::f] for k in (a, b)]
            disp = torch.from_numpy(np.stack([np.where(d > 1e-3, 1.0 / np.maximum(d, 1e-3), 0.0) for d in dep])).float()
            T_cw = lie.from_matrix(torch.from_numpy(np.linalg.inv(sc.T_wc[[a, b]])).float())
            ii, jj = torch.tensor([0]), torch.tensor([1])
            gt = reproject(T_cw, disp, K8, ii, jj).coords
            ins = (disp[0] > 0)[None] & (gt[..., 0] >= 0) & (gt[..., 0] <= ww - 1) & (gt[..., 1] >= 0) & (gt[..., 1] <= hh - 1)
            zero = coords_grid(hh, ww)[None]
            for k, (label, m) in enumerate(nets.items()):
                data = [m.prepare(im, i) for i, im in zip((a, b), ims)]
                # the DIS flow a -> b tracked through the frames between, as the VO's motion filter does
                for i in range(a + 1, b):
                    m.motion(data[0], m.prepare(cv2.resize(sc.images[i], (w, h), interpolation=cv2.INTER_AREA), i))
                m.motion(data[0], data[1])
                m.on_keyframe(data[1])
                st = m.init_edges(data, ii, jj)
                if k == 0:  # the dis matcher's measurements (the same for every checkpoint)
                    dm = m._warm.init_edges([m._dis_data(d) for d in data], ii, jj)
                    add("dis", (dm["target"] - gt).norm(dim=-1), dm["base_weight"].mean(-1), ins)
                for start, name in ((gt, "from truth"), (st["warm_target"], "from DIS"), (zero, "from zero flow")):
                    s = m.init_edges(data, ii, jj)
                    s["warm_left"][:] = 0  # the update looks up at `start` itself
                    c = start.clone()
                    for it in range(ITERATED_UPDATES if name == "from zero flow" else 1):
                        out = m.step(s, data, ii, jj, c, torch.ones(1, hh, ww), temporal=False, target_prev=c)
                        s, c = out.state, out.targets
                        if it == 0 or it == ITERATED_UPDATES - 1:
                            err, wt = (out.targets - gt).norm(dim=-1), out.weights.mean(-1)
                            key = f"{label} {name}" + (f" x{it + 1}" if it else "")
                            add(key, err, wt, ins)
                            if name == "from truth":
                                acc.setdefault(f"{label} weight-error correlation", []).append(
                                    float(np.corrcoef(err[ins].numpy(), wt[ins].numpy())[0, 1]))
        res[e.name] = {"pairs": [[int(sc.frame_ids[a]), int(sc.frame_ids[b])] for a, b in pairs],
                       **{k: float(np.mean(v)) for k, v in acc.items()}}
        log(f"{e.name}: {len(pairs)} pairs, " + ", ".join(f"{k} {v:.3f}" for k, v in res[e.name].items() if k != "pairs"))
    return res


def table(res: dict) -> str:
    names = list(res)
    rows = [k for k in res[names[0]] if k != "pairs" and not k.endswith("_weighted") and "correlation" not in k]
    lines = ["| flow (1/8 grid px) | " + " | ".join(f"{n} EPE / weighted" for n in names) + " |",
             "|---|" + "---|" * len(names)]
    for r in rows:
        lines.append(f"| {r} | " + " | ".join(f"{res[n][r]:.3f} / {res[n][r + '_weighted']:.3f}" for n in names) + " |")
    for r in [k for k in res[names[0]] if "correlation" in k]:
        lines.append(f"| {r} | " + " | ".join(f"{res[n][r]:+.2f}" for n in names) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs/train/real.yaml"), help="training config with data.real")
    ap.add_argument("--weights", action="append", default=[], metavar="LABEL=PATH", help="STVO weights (repeatable)")
    ap.add_argument("--size", default="160x120", help="working size WxH")
    ap.add_argument("--gap-s", type=float, default=0.3, help="seconds between the frames of a pair (about a keyframe)")
    ap.add_argument("--pairs", type=int, default=12, help="pairs per sequence")
    ap.add_argument("--out", default="", help="JSON file for the numbers")
    args = ap.parse_args(argv)
    weights = [tuple(w.split("=", 1)) for w in args.weights] or [("shipped", str(REPO / "checkpoints/stvo.pth"))]
    res = measure(args.config, weights, args.size, args.gap_s, args.pairs)
    print(table(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
