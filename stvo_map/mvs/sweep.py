"""Plane-sweep stereo of one reference keyframe against its source keyframes.

1. fronto-parallel planes of the reference camera, uniform in inverse depth over a range;
2. each source image is warped onto every plane (the plane-induced homography, evaluated per
   pixel as ``p_j ~ d K_j R K_i^-1 p + K_j t`` and sampled bilinearly) and compared with the
   reference by zero-mean normalised cross-correlation (ZNCC) over ``(2 r + 1)^2`` windows,
   cost ``1 - ZNCC`` in [0, 2] (robust to gain and bias changes between views);
3. the views are combined per pixel and plane by the mean of the best half of the views that see
   it (Kang, Szeliski, Chai, CVPR 2001: robust to occlusion in the other half);
4. each cost slice is aggregated by a guided filter with the reference image as guide (Hosni et
   al. 2013: edge-preserving, cost independent of the window size);
5. winner-take-all, then sub-plane refinement by the parabola through the best cost and its two
   neighbours (in inverse depth, where the planes are uniform);
6. confidence = (best ZNCC above ``min_ncc``, rescaled to [0, 1]) x peak ratio
   ``1 - c_best / c_second`` (Hu & Mordohai 2012), and 0 where the reference window has no texture
   or no source view sees the pixel.

Coarse-to-fine (``MVSConfig.coarse_to_fine``, the default): steps 1-5 run on 2 x 2 area-averaged
images with the planes, then at full resolution each pixel searches a narrow band of hypotheses
around the up-sampled coarse inverse depth (steps 2-5 again with per-pixel hypotheses; the guided
filter aggregates each band slice, an offset from the coarse surface). A quarter of the pixels
see all the planes: about a third of the single-level cost.

Memory: the warped source images of ``plane_chunk`` planes at a time, plus the aggregated cost
volume ``(D, H, W)`` float32.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from stvo_map.mvs.config import FINE_BAND, FINE_STEP, MIN_COARSE_SIZE, PEAK_EXCLUDE, UNSEEN_COST, MVSConfig
from stvo_map.mvs.filters import box_mean, guided_filter
from stvo_map.mvs.planes import PlaneFamily

# ZNCC denominator guard (variance units of [0, 1] grey): far below MIN_TEXTURE_STD^2 = 6e-5.
NCC_EPS = 1e-8


@dataclass
class SweepResult:
    """Plane-sweep output of one keyframe (torch, on the sweep's device).

    Attributes:
        depth: (H, W) z-depth (refined; valid everywhere the sweep ran).
        confidence: (H, W) in [0, 1] (photometric; 0 = no evidence).
        ncc: (H, W) best aggregated ZNCC.
        inv_planes: (D,) the inverse depths swept.
    """

    depth: torch.Tensor
    confidence: torch.Tensor
    ncc: torch.Tensor
    inv_planes: torch.Tensor


def to_grey(images_bgr: np.ndarray, device: torch.device) -> torch.Tensor:
    """(..., H, W, 3) uint8 BGR -> (..., H, W) float32 luma in [0, 1] (ITU-R BT.601 weights)."""
    x = torch.as_tensor(np.ascontiguousarray(images_bgr), device=device).float() / 255.0
    return x[..., 0] * 0.114 + x[..., 1] * 0.587 + x[..., 2] * 0.299


def depth_range(ba_depth: np.ndarray, valid: np.ndarray, percentile: float, near_margin: float,
                far_margin: float) -> tuple[float, float]:
    """Sweep range from the BA depth: its ``[p, 100 - p]`` percentiles, divided by ``near_margin``
    and multiplied by ``far_margin``."""
    d = ba_depth[valid]
    lo, hi = np.percentile(d, [percentile, 100.0 - percentile])
    return float(lo / near_margin), float(hi * far_margin)


def _pixel_rays(H: int, W: int, intr: torch.Tensor) -> torch.Tensor:
    """(3, H*W) rays ``K^-1 [u, v, 1]`` of every pixel centre."""
    fx, fy, cx, cy = intr
    v, u = torch.meshgrid(torch.arange(H, dtype=intr.dtype, device=intr.device),
                          torch.arange(W, dtype=intr.dtype, device=intr.device), indexing="ij")
    return torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)]).reshape(3, -1)


def _zncc_cost(J: torch.Tensor, ref: torch.Tensor, mean_I: torch.Tensor, var_I: torch.Tensor, ok: torch.Tensor,
               r: int) -> torch.Tensor:
    """``1 - ZNCC`` of the warped source windows against the reference windows, ``inf`` where not ``ok``.

    Args:
        J: (V, C, H, W) warped source images; ref, mean_I, var_I: (H, W) reference and its window
            mean / variance; ok: (V, C, H, W) bool (the window is inside the source image).

    Returns:
        (V, C, H, W) cost in [0, 2] (``inf`` where not ok). In-place arithmetic on the three box
        means: these volumes are the largest temporaries of the sweep.
    """
    mean_J = box_mean(J, r)
    var_J = box_mean(J * J, r).addcmul_(mean_J, mean_J, value=-1.0).clamp_min_(0.0)
    cov = box_mean(J * ref, r).addcmul_(mean_J, mean_I, value=-1.0)
    den = var_J.mul_(var_I).add_(NCC_EPS).sqrt_()
    cost = cov.div_(den).clamp_(-1.0, 1.0).neg_().add_(1.0)
    return cost.masked_fill_(~ok, float("inf"))


def _mean_of_best_half(c: torch.Tensor, n_ok: torch.Tensor) -> torch.Tensor:
    """Mean of the ``k = max(1, ceil(n / 2))`` smallest costs over the views (dim 0), ``n`` the
    views that see the pixel (their costs are finite, the others ``inf``).

    Args:
        c: (V, ...) costs; n_ok: (...) number of finite costs.

    Returns:
        (...) the mean (0 where no view sees the pixel). Up to 4 views the two smallest costs are
        found by a running minimum (3 elementwise operations per view), else by ``topk``.
    """
    V = c.shape[0]
    kmax = (V + 1) // 2
    k = torch.clamp((n_ok + 1) // 2, min=1)
    if kmax == 1:
        low = c.amin(0)
        return torch.where(torch.isfinite(low), low, torch.zeros_like(low))
    if kmax == 2:
        m1, m2 = torch.minimum(c[0], c[1]), torch.maximum(c[0], c[1])
        for v in range(2, V):
            m2 = torch.minimum(m2, torch.maximum(m1, c[v]))
            m1 = torch.minimum(m1, c[v])
        m1 = torch.where(torch.isfinite(m1), m1, torch.zeros_like(m1))
        m2 = torch.where(torch.isfinite(m2), m2, torch.zeros_like(m2))
        return torch.where(k >= 2, (m1 + m2) / 2, m1)
    c_low = torch.topk(c, kmax, dim=0, largest=False).values  # (kmax, ...) ascending
    c_low = torch.where(torch.isfinite(c_low), c_low, torch.zeros_like(c_low))
    csum = torch.cumsum(c_low, 0)
    return torch.gather(csum, 0, (k - 1).clamp(max=kmax - 1)[None]).squeeze(0) / k


def _cost_volume(ref_grey, mean_I, var_I, src, A, b, hyp, cfg: MVSConfig,
                 hyp_ok: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Aggregated matching cost of per-pixel inverse-depth hypotheses.

    Args:
        ref_grey, mean_I, var_I: (H, W) reference image and its window mean / variance.
        src: (V, 1, H, W) source images; A: (V, 3, P), b: (V, 3) the warp ``p_j ~ d A + b``.
        hyp: (D, P) inverse depth hypotheses per pixel (planes: the same in every column).
        hyp_ok: optional (P,) bool, pixels the hypotheses apply to (a slanted plane family misses
            the pixels whose rays do not meet it): elsewhere the cost is ``UNSEEN_COST``.

    Returns:
        cost (D, H, W) after best-half view selection and guided filtering, and seen (H, W) bool:
        some view saw the pixel at some hypothesis.
    """
    H, W = ref_grey.shape
    V = src.shape[0]
    Hs, Ws = src.shape[-2:]  # the source images (the reference may be a band of rows of its image)
    D = hyp.shape[0]
    r = cfg.ncc_radius
    dev = ref_grey.device
    cost = torch.empty((D, H, W), dtype=torch.float32, device=dev)
    seen_any = torch.zeros((H, W), dtype=torch.bool, device=dev)
    for c0 in range(0, D, cfg.plane_chunk):
        inv = hyp[c0:c0 + cfg.plane_chunk]  # (C, P)
        C = inv.shape[0]
        d = (1.0 / inv.clamp_min(1e-12))[None]  # (1, C, P)
        z = torch.addcmul(b[:, None, 2:3], d, A[:, None, 2])  # (V, C, P)
        front = z > 1e-9
        zs = z.clamp_min_(1e-9)
        # normalised grid coordinates ([-1, 1] over the pixel centres) written in place
        grid = torch.empty((V, C, inv.shape[1], 2), dtype=z.dtype, device=dev)
        for a, n in ((0, Ws), (1, Hs)):
            g = grid[..., a]
            torch.div(torch.addcmul(b[:, None, a:a + 1], d, A[:, None, a]), zs, out=g)
            g.mul_(2.0 / max(n - 1, 1)).sub_(1.0)
        # the window around the projection inside the source image (its centre r pixels from the border)
        lim_u, lim_v = 1.0 - 2.0 * r / max(Ws - 1, 1), 1.0 - 2.0 * r / max(Hs - 1, 1)
        inside = front & (grid[..., 0].abs() <= lim_u) & (grid[..., 1].abs() <= lim_v)
        grid = grid.reshape(V, C * H, W, 2)
        J = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)  # (V, 1, C*H, W)
        J = J.reshape(V, C, H, W)
        ok = inside.reshape(V, C, H, W)
        c = _zncc_cost(J, ref_grey, mean_I, var_I, ok, r)
        # mean of the best half of the views that see the pixel (at least one)
        n_ok = ok.sum(0)  # (C, H, W)
        best = _mean_of_best_half(c, n_ok)
        cost[c0:c0 + C] = torch.where(n_ok > 0, best, torch.full_like(best, UNSEEN_COST))
        seen_any |= (n_ok > 0).any(0)
    if hyp_ok is not None:
        cost.masked_fill_(~hyp_ok.reshape(1, H, W), UNSEEN_COST)
        seen_any &= hyp_ok.reshape(H, W)
    return guided_filter(mean_I, var_I, ref_grey, cost, cfg.guided_radius, cfg.guided_eps), seen_any


def _parabola(cost: torch.Tensor, c_best: torch.Tensor, idx: torch.Tensor):
    """Sub-sample minimum of the parabola through the best cost and its two neighbours.

    Returns:
        offset (H, W) in [-0.5, 0.5] hypothesis steps, the parabola's minimum cost, and interior
        (H, W) bool: the minimum is not at an end of the hypotheses and the parabola is convex.
    """
    D = cost.shape[0]
    cm = torch.gather(cost, 0, (idx - 1).clamp(0, D - 1)[None])[0]
    cp = torch.gather(cost, 0, (idx + 1).clamp(0, D - 1)[None])[0]
    curv = cm - 2 * c_best + cp
    interior = (idx > 0) & (idx < D - 1) & (curv > 0)
    offset = torch.where(interior, 0.5 * (cm - cp) / curv.clamp_min(1e-12), torch.zeros_like(curv)).clamp(-0.5, 0.5)
    c_ref = c_best - 0.25 * (cm - cp) * offset
    c_ref = torch.where(interior, torch.minimum(c_ref, c_best), c_best)
    return offset, c_ref, interior


def _warp_params(H: int, W: int, intr_ref: np.ndarray, intr_src: np.ndarray, T_src_ref: np.ndarray,
                 dev: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The plane warp ``p_j ~ d A + b`` of every reference pixel into every source view.

    Returns:
        A (V, 3, H*W) ``K_j R K_i^-1 p`` and b (V, 3) ``K_j t``, float32.
    """
    intr_r = torch.as_tensor(np.asarray(intr_ref, np.float64), device=dev)
    rays = _pixel_rays(H, W, intr_r)  # (3, P) float64
    A, b = [], []
    for v in range(len(T_src_ref)):
        fx, fy, cx, cy = (float(x) for x in intr_src[v])
        Kj = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64, device=dev)
        T = torch.as_tensor(T_src_ref[v], dtype=torch.float64, device=dev)
        A.append((Kj @ T[:3, :3] @ rays).float())
        b.append((Kj @ T[:3, 3]).float())
    return torch.stack(A), torch.stack(b)


@dataclass
class _Level:
    """Winner-take-all result of one sweep level, (H, W) each."""

    inv: torch.Tensor  # refined inverse depth
    cost: torch.Tensor  # the refined (parabola) minimum of the aggregated cost
    photo: torch.Tensor  # best ZNCC above min_ncc, rescaled to [0, 1]
    pkr: torch.Tensor  # peak ratio against the second basin (1 when not computed)
    ok: torch.Tensor  # textured, seen, minimum inside the hypotheses


def _sweep_level(ref_grey: torch.Tensor, src_grey: torch.Tensor, intr_ref: np.ndarray, intr_src: np.ndarray,
                 T_src_ref: np.ndarray, hyp: torch.Tensor, step: torch.Tensor, cfg: MVSConfig,
                 peak_ratio: bool, hyp_ok: torch.Tensor | None = None) -> _Level:
    """Cost volume, winner-take-all and parabola refinement over hypotheses ``hyp`` (D, H*W)
    spaced ``step`` apart in inverse depth ((H*W,) or scalar), applying where ``hyp_ok`` ((H*W,)
    bool, None: everywhere)."""
    H, W = ref_grey.shape
    r = cfg.ncc_radius
    mean_I = box_mean(ref_grey, r)
    var_I = (box_mean(ref_grey * ref_grey, r) - mean_I**2).clamp_min(0.0)
    textured = var_I >= cfg.min_texture_std**2
    A, b = _warp_params(H, W, intr_ref, intr_src, T_src_ref, ref_grey.device)
    cost, seen_any = _cost_volume(ref_grey, mean_I, var_I, src_grey[:, None], A, b, hyp, cfg, hyp_ok)
    D = cost.shape[0]
    c_best, idx = cost.min(0)  # (H, W)
    offset, c_ref, interior = _parabola(cost, c_best, idx)
    hyp3 = hyp.reshape(D, H, W)
    inv = torch.gather(hyp3, 0, idx[None])[0] + offset * step.reshape(-1).expand(H * W).reshape(H, W)
    photo = ((1.0 - c_ref - cfg.min_ncc) / (1.0 - cfg.min_ncc)).clamp(0.0, 1.0)
    if peak_ratio:
        planes = torch.arange(D, device=cost.device)[:, None, None]
        far = (planes - idx[None]).abs() > PEAK_EXCLUDE
        c_second = torch.where(far, cost, torch.full_like(cost, float("inf"))).min(0).values
        pkr = torch.where(torch.isfinite(c_second) & (c_second > 0),
                          1.0 - c_ref.clamp_min(0.0) / c_second.clamp_min(1e-12), torch.zeros_like(c_ref)).clamp(0.0, 1.0)
    else:
        pkr = torch.ones_like(photo)
    # a minimum at the end of the hypotheses is a clipped one, not a located one
    return _Level(inv=inv, cost=c_ref, photo=photo, pkr=pkr, ok=textured & seen_any & interior)


def half_resolution(grey: torch.Tensor, intr: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """2 x 2 area down-sampling of ``(..., H, W)`` images and their ``(..., 4)`` intrinsics
    (pixel centres: ``c -> (c - 0.5) / 2``, the convention ``s (c + 0.5) - 0.5`` with s = 1/2)."""
    H, W = grey.shape[-2:]
    small = F.avg_pool2d(grey.reshape(-1, 1, H, W), 2).reshape(*grey.shape[:-2], H // 2, W // 2)
    intr = np.asarray(intr, np.float64).copy()
    intr[..., :2] *= 0.5
    intr[..., 2:] = (intr[..., 2:] - 0.5) * 0.5
    return small, intr


def _family_hypotheses(fam: PlaneFamily, intr: np.ndarray, H: int, W: int, D: int, dev: torch.device,
                       with_hyp: bool = True):
    """Per-pixel inverse depths of ``D`` planes of a family: ``w = (n . r) / rho`` for the ray ``r``
    (``r_z = 1``) of each pixel.

    Returns:
        hyp (D, H*W) (None unless ``with_hyp``), step (H*W,) the spacing of consecutive planes in
        inverse depth, and ok (H*W,) bool (the ray meets the planes in front of the camera).
    """
    rays = _pixel_rays(H, W, torch.as_tensor(np.asarray(intr, np.float64), device=dev))
    nr = (torch.as_tensor(np.asarray(fam.normal, np.float64), device=dev) @ rays).float()  # (P,)
    ok = nr > 0
    u = torch.linspace(1.0 / fam.rho_min, 1.0 / fam.rho_max, D, device=dev, dtype=torch.float32)  # near -> far
    nr_ok = torch.where(ok, nr, torch.ones_like(nr))  # placeholder planes where the rays miss them
    return (nr_ok[None] * u[:, None] if with_hyp else None), nr_ok * (u[1] - u[0]), ok


def _sweep_family(ref: torch.Tensor, src: torch.Tensor, intr_ref: np.ndarray, intr_src: np.ndarray,
                  T_src_ref: np.ndarray, fam: PlaneFamily, D: int, cfg: MVSConfig) -> _Level:
    """:func:`_sweep_level` over ``D`` planes of a family, on the band of rows whose rays meet them
    (a road plane: below the horizon), widened by the reach of the ZNCC window and the guided
    filter so that the band's pixels get what the whole image would give them."""
    dev = ref.device
    h, w = ref.shape
    _, _, fok = _family_hypotheses(fam, intr_ref, h, w, D, dev, with_hyp=False)
    rows = torch.nonzero(fok.reshape(h, w).any(1)).reshape(-1)
    out = _Level(inv=torch.ones((h, w), device=dev), cost=torch.full((h, w), float("inf"), device=dev),
                 photo=torch.zeros((h, w), device=dev), pkr=torch.zeros((h, w), device=dev),
                 ok=torch.zeros((h, w), dtype=torch.bool, device=dev))
    if len(rows) == 0:
        return out
    reach = cfg.ncc_radius + 2 * cfg.guided_radius  # ZNCC box, then the guided filter's two boxes
    r0, r1 = max(0, int(rows[0]) - reach), min(h, int(rows[-1]) + 1 + reach)
    intr_band = np.asarray(intr_ref, np.float64).copy()
    intr_band[3] -= r0  # the band's rows start at r0
    hyp, fstep, ok_band = _family_hypotheses(fam, intr_band, r1 - r0, w, D, dev)
    lv = _sweep_level(ref[r0:r1], src, intr_band, intr_src, T_src_ref, hyp, fstep, cfg, peak_ratio=True,
                      hyp_ok=ok_band)
    for name in ("inv", "cost", "photo", "pkr", "ok"):
        getattr(out, name)[r0:r1] = getattr(lv, name)
    return out


def _pick(a: _Level, b: _Level) -> tuple[_Level, torch.Tensor]:
    """Per pixel the level with the lower refined cost among those that located a minimum
    (Gallup et al. 2007: the best sweep direction per pixel); also returns where ``b`` won."""
    use_b = b.ok & (~a.ok | (b.cost < a.cost))

    def w(x, y):
        return torch.where(use_b, y, x)

    return _Level(inv=w(a.inv, b.inv), cost=w(a.cost, b.cost), photo=w(a.photo, b.photo), pkr=w(a.pkr, b.pkr),
                  ok=a.ok | b.ok), use_b


def plane_sweep(ref_grey: torch.Tensor, src_grey: torch.Tensor, intr_ref: np.ndarray, intr_src: np.ndarray,
                T_src_ref: np.ndarray, d_min: float, d_max: float, cfg: MVSConfig,
                family: PlaneFamily | None = None) -> SweepResult:
    """Depth and confidence of the reference keyframe.

    With ``cfg.coarse_to_fine`` (and images of at least ``2 * MIN_COARSE_SIZE`` pixels a side) the
    planes are swept at half resolution, then each full-resolution pixel searches a narrow band of
    ``2 * FINE_BAND + 1`` inverse depths, ``FINE_STEP`` plane steps apart, around the up-sampled
    coarse inverse depth; the peak ratio comes from the coarse sweep (the band is too narrow for a
    second basin), the ZNCC and the sub-plane refinement from the full-resolution one.

    With a ``family`` of slanted planes (e.g. parallel to the road: :mod:`stvo_map.mvs.planes`) its
    ``family.num_planes`` planes are swept too, and each pixel keeps the direction
    with the lower cost (at the coarse level); the fine band of a pixel that chose the family is
    spaced along it.

    Args:
        ref_grey: (H, W) float32 reference image in [0, 1].
        src_grey: (V, H, W) float32 source images.
        intr_ref: (4,) fx fy cx cy; intr_src: (V, 4).
        T_src_ref: (V, 4, 4) reference-camera -> source-camera transforms (``T_cw[j] @ T_wc[i]``).
        d_min, d_max: sweep range (z-depth, > 0).
        cfg: :class:`MVSConfig`.
        family: a second sweep direction, or None.

    Returns:
        :class:`SweepResult`.
    """
    dev = ref_grey.device
    H, W = ref_grey.shape
    D = cfg.num_planes
    inv_planes = torch.linspace(1.0 / d_min, 1.0 / d_max, D, device=dev, dtype=torch.float32)  # near -> far
    step = inv_planes[1] - inv_planes[0]  # negative: near -> far

    def sweep_both(ref, src, i_ref, i_src, h, w):
        lv = _sweep_level(ref, src, i_ref, i_src, T_src_ref, inv_planes[:, None].expand(D, h * w), step, cfg,
                          peak_ratio=True)
        if family is None:
            return lv, None
        return _pick(lv, _sweep_family(ref, src, i_ref, i_src, T_src_ref, family, family.num_planes, cfg))

    if not (cfg.coarse_to_fine and min(H, W) >= 2 * MIN_COARSE_SIZE):
        lv, _ = sweep_both(ref_grey, src_grey, intr_ref, intr_src, H, W)
        conf = lv.photo * lv.pkr * lv.ok
        return SweepResult(depth=1.0 / lv.inv.clamp_min(1e-12), confidence=conf, ncc=lv.photo, inv_planes=inv_planes)

    ref_c, intr_ref_c = half_resolution(ref_grey, intr_ref)
    src_c, intr_src_c = half_resolution(src_grey, intr_src)
    Hc, Wc = ref_c.shape
    co, use_f = sweep_both(ref_c, src_c, intr_ref_c, intr_src_c, Hc, Wc)

    def up(x):  # (Hc, Wc) -> (H, W), pixel centres aligned (align_corners=False is the 2 x 2 pooling's)
        return F.interpolate(x[None, None].float(), size=(H, W), mode="bilinear", align_corners=False)[0, 0]

    inv_c = up(co.inv)
    pkr_c = up(co.pkr * co.ok)
    fine_step = step * FINE_STEP
    if use_f is not None:  # the band of pixels that chose the family runs along its planes
        _, fstep, fok = _family_hypotheses(family, intr_ref, H, W, family.num_planes, dev, with_hyp=False)
        on_f = F.interpolate(use_f[None, None].float(), size=(H, W), mode="nearest")[0, 0].reshape(-1) > 0.5
        fine_step = torch.where(on_f & fok, fstep * FINE_STEP, fine_step.expand(H * W))
    k = torch.arange(-FINE_BAND, FINE_BAND + 1, device=dev, dtype=torch.float32)
    hyp = (inv_c.reshape(1, -1) + k[:, None] * fine_step).clamp_min(float(1.0 / d_max) * 0.5)
    fi = _sweep_level(ref_grey, src_grey, intr_ref, intr_src, T_src_ref, hyp, fine_step, cfg, peak_ratio=False)
    conf = fi.photo * pkr_c * fi.ok
    return SweepResult(depth=1.0 / fi.inv.clamp_min(1e-12), confidence=conf, ncc=fi.photo, inv_planes=inv_planes)
