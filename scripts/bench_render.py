#!/usr/bin/env python
"""Benchmark of the map renderers (viewers): ray casting (the default) vs Open3D's OffscreenRenderer.

A synthetic room (``stvo.data.synthetic``, 20 frames at 120x160, ground-truth depths) is fused into
a TSDF mesh (``stvo_map.fusion.tsdf``); the overview view of it is rendered at several image sizes with

* ``raycast``: :func:`viewers.raycast_renderer.render_mesh` (back-face culling on, the default);
* ``raycast-nocull``: the same without culling (one ray cast per pixel);
* ``open3d``: :func:`viewers.o3d_renderer.render_open3d` (Filament; here Vulkan on llvmpipe),
  skipped where the subprocess probe fails.

Times are the best of ``--repeats`` runs after one warm-up; ``ratio`` is the time relative to
``raycast`` at the same size, in the same process. ``diff`` is the mean absolute RGB difference
between ``open3d`` and ``raycast-nocull`` with exact (unshaded) colours over the pixels both cover
(the two backends draw the same thing: Filament has no back-face culling here).

Usage:
    .venv/bin/python scripts/bench_render.py            # table, outputs/bench_render.json
    .venv/bin/python scripts/bench_render.py --quick    # one size, one repeat
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np


def _best(fn, repeats: int) -> tuple[float, object]:
    fn()  # warm-up (BVH build caches, renderer creation)
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="320x240,640x480,960x720", help="image sizes WxH, comma separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="320x240 only, 1 repeat")
    ap.add_argument("--out", default="outputs/bench_render.json")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.repeats = "320x240", 1

    from stvo.data.synthetic import SynthConfig, render_sequence
    from stvo.vo.keyframe_set import KeyframeSet
    from stvo_map.fusion.tsdf import FusionConfig, fuse_keyframes
    from viewers.map_render import MapRenderConfig, default_camera
    from viewers.o3d_renderer import offscreen_available, render_open3d
    from viewers.raycast_renderer import RasterConfig, render_mesh

    seq = render_sequence(SynthConfig(frames=20, height=120, width=160, seed=0, noise_sigma=0.0,
                                      exposure_variation=0.0, texture_size=64))
    disps = (1.0 / np.maximum(seq.depths, 1e-6)).astype(np.float32)
    n = len(disps)
    kfs = KeyframeSet(seq.timestamps, np.arange(n), seq.T_wc, np.tile(seq.intrinsics, (n, 1)), disps[:, ::8, ::8],
                      disps, np.ones_like(disps), seq.images)
    mesh = fuse_keyframes(kfs, FusionConfig(progress=False)).mesh
    have_o3d = offscreen_available()
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        cam = default_camera(mesh, MapRenderConfig(width=w, height=h), trajectory=kfs.T_wc)
        exact_nocull = RasterConfig(shading=0.0, cull_backfaces=False)
        t_rc, _ = _best(lambda: render_mesh(mesh, cam, RasterConfig()), args.repeats)
        t_nc, fb_nc = _best(lambda: render_mesh(mesh, cam, exact_nocull), args.repeats)
        row = {"size": size, "raycast_s": t_rc, "raycast_nocull_s": t_nc, "open3d_s": None, "diff": None}
        if have_o3d:
            t_o3, fb_o3 = _best(lambda: render_open3d(mesh, cam, exact_nocull), args.repeats)
            both = fb_nc.mask & fb_o3.mask
            row["open3d_s"] = t_o3
            row["diff"] = float(np.abs(fb_nc.rgb[both].astype(int) - fb_o3.rgb[both].astype(int)).mean())
            row["coverage_agreement"] = float((fb_nc.mask == fb_o3.mask).mean())
        rows.append(row)

    print(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces; open3d offscreen: {have_o3d}")
    print(f"{'size':>9} {'raycast ms':>11} {'nocull ms':>10} {'ratio':>6} {'open3d ms':>10} {'ratio':>6} {'RGB diff':>9}")
    for r in rows:
        o3 = f"{1000 * r['open3d_s']:10.1f} {r['open3d_s'] / r['raycast_s']:6.2f}" if r["open3d_s"] else f"{'-':>10} {'-':>6}"
        diff = f"{r['diff']:9.2f}" if r["diff"] is not None else f"{'-':>9}"
        print(f"{r['size']:>9} {1000 * r['raycast_s']:11.1f} {1000 * r['raycast_nocull_s']:10.1f} "
              f"{r['raycast_nocull_s'] / r['raycast_s']:6.2f} {o3} {diff}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "mesh_faces": int(len(mesh.faces)), "open3d_available": have_o3d,
                               "machine": platform.platform(), "repeats": args.repeats}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
