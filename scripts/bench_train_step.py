"""CPU cost of one training step under the recipe's main choices (a short table, JSON).

Every variant runs the same clips (the same steps of the same config) in one process, alternating,
and reports the median process (CPU) time of a step after one warm-up step: forward (the unrolled
update iterations with BA), losses and backward, plus the optimiser step. Variants differ from the
config in one choice each: crop size, iterations, clip length / edges, frozen feature encoder,
bfloat16 autocast, correlation lookup (``model.corr``).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/bench_train_step.py --config configs/train/real.yaml \\
        --steps 3 --out /tmp/bench_train_step.json
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# name -> overrides {section: {key: value}} of the config (the first row is the config itself)
VARIANTS = {
    "config": {},
    "96x128 crop": {"data": {"image_size": [96, 128]}},
    "120x160 crop": {"data": {"image_size": [120, 160]}},
    "4 iterations": {"model": {"iters": 4}},
    "8 iterations": {"model": {"iters": 8}},
    "4 frames, <= 8 edges": {"data": {"clip_frames": 4, "max_edges": 8}},
    "5 frames, <= 8 edges": {"data": {"max_edges": 8}},
    "frozen feature encoder": {"model": {"freeze": ["fnet"]}},
    "frozen fnet + cnet": {"model": {"freeze": ["fnet", "cnet"]}},
    "float32 (no autocast)": {"optim": {"amp_cpu": False}},
    "on-demand correlation": {"model": {"corr": "on_demand"}},
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs/train/real.yaml"))
    ap.add_argument("--steps", type=int, default=3, help="timed steps per variant (after one warm-up)")
    ap.add_argument("--variants", default="", help="comma list of variant names (default: all)")
    ap.add_argument("--out", default="", help="JSON output")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from stvo.train.config import from_dict, load_config
    from stvo.train.real_scenes import load_real, parse_entries
    from stvo.train.trainer import Trainer, build_model

    base = load_config(args.config)
    names = [n for n in args.variants.split(",") if n] or list(VARIANTS)
    entries = parse_entries(base.data.real, base.data.real_root)
    rows = {}
    scenes_by_size = {}
    setups = {}
    for name in names:
        raw = copy.deepcopy(base.to_dict())
        for sec, kv in VARIANTS[name].items():
            raw[sec].update(kv)
        raw["run"]["progress"] = False
        cfg = from_dict(raw)
        size = tuple(cfg.data.image_size)
        if size not in scenes_by_size:  # real training scenes only: the step's cost does not depend on the source
            scenes_by_size[size] = load_real(entries, "train", size, cfg.data.cache_dir)
        tr = Trainer(cfg, log=lambda m: None)
        torch.manual_seed(0)
        model = build_model(cfg)
        if cfg.model.init:
            from stvo.net.checkpoint import load_checkpoint
            load_checkpoint(cfg.model.init, model=model)
        for mod in cfg.model.freeze:
            getattr(model, mod).requires_grad_(False)
        opt, sched = tr._make_optim(model)
        model.train()
        setups[name] = (tr, model, opt, sched, scenes_by_size[size])
        rows[name] = []
    for k in range(args.steps + 1):  # alternate the variants: load drifts affect each alike
        for name in names:
            tr, model, opt, sched, scenes = setups[name]
            t0 = time.process_time()
            tr.train_step(model, opt, sched, 1000 + k, scenes)
            if k:
                rows[name].append(time.process_time() - t0)
    ref = float(np.median(rows[names[0]]))
    print(f"| variant | CPU s / step | vs {names[0]} |\n|---|---|---|")
    out = {}
    for name in names:
        med = float(np.median(rows[name]))
        out[name] = {"cpu_s_per_step": med, "all": rows[name]}
        print(f"| {name} | {med:.2f} | {ref / med:.2f}x |")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
