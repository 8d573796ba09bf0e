"""``stvo-map fuse RUN_DIR``: keyframes -> mesh, point cloud, camera scene, COLMAP / nerfstudio.

Reads ``RUN_DIR/keyframes.npz`` (written by ``stvo-map run``) and writes into ``--out``
(default ``RUN_DIR/map``): ``mesh.{ply,glb,obj}``, ``points.ply``, ``cameras.glb``, ``map.json``
(settings and counts), and on request ``colmap/`` (``images/`` + ``sparse/0``) and
``nerfstudio/`` (``transforms.json`` + ``images/``).

The output folder holds the outputs of the latest fuse only: re-running into the same folder
replaces every output, and deletes the outputs of the earlier fuse (listed in its ``map.json``) that
the new options do not produce (e.g. ``mesh.obj`` after ``--formats ply``, ``colmap/`` without
``--colmap``); other files in it are kept.

Ctrl-C / SIGTERM (stvo.utils.interrupt) stops at the next keyframe of the stereo, the consistency
filter or the TSDF: the stereo's finished keyframes are kept in ``depths.npz`` (the others with
their BA depth), no mesh is made from a part of the keyframes, ``map.json`` says ``"partial": true``
and ``"stopped_in"``; an earlier fuse's files are left as they were; exit code 130 / 143.

``--depth`` chooses the keyframe depth that is fused: ``ba``, the VO's bundle-adjusted depth as
stored in ``keyframes.npz`` (1/8 resolution, upsampled), or ``mvs``, dense multi-view stereo on the
keyframes' full-resolution images with the VO's poses (a plane sweep with ZNCC over the best
neighbouring keyframes, fronto-parallel planes plus planes along the ground, guided-filter
aggregation, sub-plane refinement, multi-view geometric consistency, an edge-aware filter against
flying pixels; pixels without image evidence are interpolated or take the BA depth). With ``mvs``
the refined depths, per-pixel confidences and inverse-depth uncertainties go to ``OUT/depths.npz``
(keys ``depth``, ``confidence``, ``inv_sigma``, ``method``, ``views``, ``source_index``) and the
consistency filter and TSDF fusion use them (the filter admits differences up to
``--filter-sigmas`` standard deviations of that uncertainty: far depths seen with little parallax
are less precise); ``keyframes.npz`` is left unchanged. Keyframes
with no overlapping keyframe (or a one-keyframe run) keep their BA depth, with a warning. The
default, ``auto``, is ``mvs`` for the keyframes of ``stvo-map run`` (``run.json`` says so; stereo
depth beat the BA depth on every VO run measured, docs/experiments.md) and ``ba`` for a ``keyframes.npz``
written by another tool, whose depth may be measured (a depth sensor, ground truth) and is fused as
stored.

With ``--reference INPUT`` (a TartanAir, TUM RGB-D or ETH3D sequence, or a synthetic one from
``stvo-map synth``: ground-truth depth and poses), the map is moved into the ground-truth frame by
the Sim(3) alignment of the keyframe trajectory to the ground truth, and compared with a cloud
back-projected from the ground-truth depth over the keyframes' time span: accuracy, completeness,
Chamfer distance (metres), precision / recall / F-score at ``--reference-threshold`` metres (default
1 % of the reference's extent), for the mesh and the point cloud; printed and written to
``map.json`` under ``metrics``.

With ``--depth-prior dav2 --depth-weights depth_anything_v2_vits.pth`` (your copy of the official
Depth Anything V2 Small checkpoint; nothing is downloaded), the monocular prior is run once per
keyframe, its scale and shift are fitted robustly to the keyframe's multi-view consistent depth,
and it fills the other pixels (textureless walls, sky, far road: low confidence); the consistency
filter then runs again on the filled depth. ``map.json`` reports the fits and how many prior pixels were fused.
"""
from __future__ import annotations

import argparse
import sys

from stvo.io.run_dir import KEYFRAMES_FILE, MAP_DIR, MAP_JSON, RunDir
from stvo_map.commands.args import add_export_args, add_rerun_arg, choice_list
from stvo_map.commands.depth_args import add_depth_prior_args
from stvo_map.export.mesh import MESH_FORMATS
from stvo_map.fusion.tsdf import DEPTH_MAX_PERCENTILE, MAX_REL_DEPTH_TOL, MIN_CONSISTENT, REL_DEPTH_TOL, SIGMA_TOL
from stvo_map.mvs.config import FUSION_MIN_CONSISTENT, NUM_PLANES, NUM_VIEWS
from stvo_map.mvs.pipeline import DEPTH_METHODS
from stvo_map.pipeline import DEPTH_AUTO, MapOptions
from stvo_map.quality.map_metrics import DEFAULT_REFERENCE_FRAMES

# Depth fused by default: auto = mvs for the keyframes of `stvo-map run`, ba (as stored) for
# keyframes written by other tools (stvo_map.pipeline.resolve_depth says why).
DEFAULT_DEPTH = DEPTH_AUTO
# what the map stages use --depth-prior for (its help text in fuse and all)
DEPTH_PRIOR_USE = ("fitted per keyframe to the multi-view consistent keyframe depth and used where the depth "
                   "is not (the consistency filter then runs again)")


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


_formats = choice_list(MESH_FORMATS, "mesh format", file_suffixes=True)

EPILOG = """examples:
  stvo-map fuse outputs/run
  stvo-map fuse outputs/run --depth mvs --formats ply,glb
  stvo-map fuse outputs/run --depth ba --voxel 0.02 --out outputs/run/map_ba
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fuse",
        help="fuse keyframes into a TSDF mesh and point cloud; export COLMAP / nerfstudio",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help=f"folder with {KEYFRAMES_FILE} (from 'stvo-map run')")
    p.add_argument("--out", default=None, help=f"output folder (default RUN_DIR/{MAP_DIR}); it keeps the latest "
                   "fuse's outputs only: stale formats / colmap / nerfstudio of an earlier fuse are deleted")
    add_map_args(p)
    p.add_argument("--device", default="auto", help="torch device of --depth mvs and --depth-prior: cpu, cuda, cuda:N or auto (default)")
    add_export_args(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_rerun_arg(p, "the keyframe cameras and depths, the trajectory, the mesh and the point cloud")
    add_depth_prior_args(p, DEPTH_PRIOR_USE)
    p.set_defaults(func=run)


def add_map_args(p: argparse.ArgumentParser) -> list[argparse.Action]:
    """The options of the map stages that ``fuse`` and ``all`` share (keyframe depth, fusion, scale,
    mesh formats, map metrics); their values become a :class:`stvo_map.pipeline.MapOptions`
    (:func:`map_options`). Returns their actions."""
    scale = p.add_mutually_exclusive_group()
    return [
        p.add_argument("--voxel", type=_positive, default=None, help="TSDF voxel size in scene units (default: from depth statistics)"),
        p.add_argument("--depth-max", type=_positive, default=None, help=f"ignore depths beyond this (default: {DEPTH_MAX_PERCENTILE:g}th percentile)"),
        scale.add_argument("--scale", type=_positive, default=1.0, help="multiply depths and positions (e.g. a metric scale)"),
        scale.add_argument("--scale-from", metavar="REF", default=None,
                           help="metric scale from a ground-truth trajectory (TUM / KITTI / EuRoC) or a COLMAP model folder"),
        p.add_argument("--formats", type=_formats, default=list(MESH_FORMATS), help="mesh formats, comma separated (default ply,glb,obj)"),
        p.add_argument("--depth", choices=[DEPTH_AUTO, *DEPTH_METHODS], default=DEFAULT_DEPTH,
                       help="keyframe depth to fuse: ba (as stored: the VO's 1/8-resolution BA depth), mvs (multi-view "
                            "stereo on the full-resolution keyframes) or auto (default: mvs for a run of stvo-map run, "
                            "ba for keyframes written by other tools, which may carry measured depth)"),
        p.add_argument("--mvs-views", type=int, default=None, metavar="N",
                       help=f"source keyframes per keyframe for --depth mvs (default {NUM_VIEWS})"),
        p.add_argument("--mvs-size", default="auto", metavar="auto|WxH|N|native",
                       help="pixel budget of MVS and fusion: keyframes above it are resized to it, aspect ratio kept "
                            "(default auto: 320x240 = 76,800 pixels, the size the MVS settings were chosen for; WxH: "
                            "the budget W*H; N: N pixels; native: the keyframes' own size)"),
        p.add_argument("--mvs-planes", type=int, default=None, metavar="N",
                       help=f"depth planes swept for --depth mvs (default {NUM_PLANES})"),
        p.add_argument("--no-filter", action="store_true", help="skip the multi-view depth consistency filter"),
        p.add_argument("--filter-tol", type=_positive, default=None, help=f"relative depth tolerance of the filter (default {REL_DEPTH_TOL})"),
        p.add_argument("--filter-sigmas", type=float, default=None, metavar="N",
                       help=f"with --depth mvs the filter also admits depths that differ by up to N standard "
                            f"deviations of the stereo's depth uncertainty, at most {MAX_REL_DEPTH_TOL:g} of the depth "
                            f"(default {SIGMA_TOL:g}; 0: the relative tolerance only)"),
        p.add_argument("--min-views", type=int, default=None, help=f"neighbouring keyframes that must agree (default {MIN_CONSISTENT}; "
                       f"{FUSION_MIN_CONSISTENT} with --depth mvs, whose depth is cross-checked already)"),
        p.add_argument("--reference", metavar="INPUT", default=None,
                       help="dataset with ground-truth depth + poses (TartanAir, TUM, ETH3D, synthetic): report map metrics"),
        p.add_argument("--reference-threshold", type=_positive, default=None, metavar="M",
                       help="precision / recall distance in metres (default: 1%% of the reference extent)"),
        p.add_argument("--reference-frames", type=int, default=None, metavar="N",
                       help=f"most ground-truth frames in the reference cloud (default {DEFAULT_REFERENCE_FRAMES})"),
    ]


def map_options(args: argparse.Namespace, out: str | None, device: str, colmap: bool, nerfstudio: bool,
                progress: bool, depth_prior=None) -> MapOptions:
    """The :class:`~stvo_map.pipeline.MapOptions` of the values :func:`add_map_args` parsed into
    ``args``, with the options that ``fuse`` and ``all`` spell differently given explicitly."""
    from stvo_map.fusion.map_size import parse_mvs_size

    return MapOptions(out=out, depth=args.depth, mvs_views=args.mvs_views, mvs_planes=args.mvs_planes,
                      mvs_size=parse_mvs_size(args.mvs_size), device=device, scale=args.scale,
                      scale_from=args.scale_from, voxel=args.voxel, depth_max=args.depth_max,
                      filter=not args.no_filter, filter_tol=args.filter_tol, filter_sigmas=args.filter_sigmas,
                      min_views=args.min_views, formats=args.formats, reference=args.reference,
                      reference_threshold=args.reference_threshold, reference_frames=args.reference_frames,
                      colmap=colmap, nerfstudio=nerfstudio, depth_prior=depth_prior, progress=progress)


def run(args: argparse.Namespace) -> int:
    from viewers.rerun_log import rerun_for

    opts = map_options(args, out=args.out, device=args.device, colmap=args.colmap, nerfstudio=args.nerfstudio,
                       progress=not args.no_progress)
    opts.check()
    rlog, rlog_owned = rerun_for(args)  # a missing rerun-sdk fails before the fusion
    if args.depth_prior != "none" or args.depth_weights is not None:
        from stvo.utils.device import pick_device
        from stvo_map.commands.depth_args import load_depth_prior

        opts.depth_prior = load_depth_prior(args, pick_device(None if args.device == "auto" else args.device))
    return fuse(args.run_dir, opts, rlog, rlog_owned)


def fuse(run_dir: str, opts: MapOptions, rlog=None, rlog_owned: bool = False) -> int:
    """The map stages on ``run_dir`` (:func:`stvo_map.pipeline.fuse_map`) and what ``fuse`` prints;
    ``rlog``: a Rerun recording to log the map into (closed here when ``rlog_owned``)."""
    from stvo.utils.interrupt import current as current_stop
    from stvo_map.pipeline import fuse_map

    stop = current_stop()
    stop.enter("keyframe")  # from here a Ctrl-C waits for the keyframe at work (MVS, filter, TSDF)
    summary = fuse_map(RunDir(run_dir), opts)
    for w in summary.get("depth", {}).get("warnings", []):
        print(f"stvo-map fuse: warning: {w}", file=sys.stderr)
    if summary.get("partial"):
        done = summary.get("depth", {}).get("keyframes_mvs")
        print(f"stvo-map fuse: stopped in {summary['stopped_in']}"
              + (f" ({done} of {summary['keyframes']} keyframes have stereo depth)" if done is not None else "")
              + f": no map written; {MAP_JSON} says partial", file=sys.stderr)
        for p in summary["files"]:
            print(f"  wrote {p}")
        if rlog is not None and rlog_owned:
            rlog.close()
        return stop.exit_code
    s = summary["stats"]
    if summary["depth"]["method"] == "mvs":
        dd = summary["depth"]
        print(f"MVS depth: {dd['keyframes_mvs']} of {s['keyframes']} keyframes, {100 * dd['confident_fraction']:.1f} % "
              f"of pixels confident, {dd['seconds_per_keyframe']:.2f} s per keyframe")
    ms = summary["map_size"]
    print(f"map size: {ms['size'][0]}x{ms['size'][1]} "
          + (f"(keyframes resized to the --mvs-size budget of {ms['budget']} pixels)" if ms["resized"] else
             "(the keyframes' own size)"))
    print(
        f"fused {s['keyframes']} keyframes ({s['pixels_fused']} of {s['pixels_valid']} pixels kept), "
        f"voxel {summary['voxel_size']:.4g}: mesh {s['vertices']} vertices / {s['faces']} faces, {s['points']} points"
    )
    if "depth_prior" in s:
        print(f"depth prior: {s['depth_prior']['pixels_from_prior']} pixels filled, "
              f"{s['depth_prior']['pixels_fused_from_prior']} of them fused")
    for p in summary["files"]:
        print(f"  wrote {p}")
    if rlog is not None:
        _log_map(rlog, run_dir, opts.out, summary, shared=not rlog_owned)
        if rlog_owned:
            rlog.close()
        print(f"  wrote {rlog.path}" if rlog_owned else f"  logged the map to {rlog.path}")
    for p in summary["removed"]:
        print(f"  removed stale {p}")
    if "metrics" in summary:
        from stvo_map.quality.map_reference import format_metrics

        for line in format_metrics(summary["metrics"]):
            print(line)
    return 0


def _log_map(rlog, run_dir: str, out: str | None, summary: dict, shared: bool) -> None:
    """Log the written map (and, unless the run already logged them, the keyframes) to Rerun."""
    from viewers.geometry_io import load_geometry

    rd = RunDir(run_dir)
    md = rd.map_dir(out)
    mesh_file, points_file = md.find_mesh(), md.find_points()
    mesh = load_geometry(mesh_file) if mesh_file is not None else None
    points = load_geometry(points_file) if points_file is not None else None
    if not shared:  # a fuse of its own: cameras in the map's units (--scale)
        from stvo_map.fusion.tsdf import scale_keyframes

        kfs = rd.load_keyframes()
        if summary.get("scale", 1.0) != 1.0:
            kfs = scale_keyframes(kfs, summary["scale"])
        rlog.log_trajectory(kfs.T_wc, kfs.intrinsics[0], kfs.image_size, frame_index=kfs.frame_index)
        rlog.log_keyframes(kfs)
    rlog.log_map(mesh=mesh, points=points)
