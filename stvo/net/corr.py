"""Correlation volumes with DROID's lookup semantics.

Two implementations return the same values (within float rounding):

* :class:`CorrPyramid` -- DROID's ``CorrBlock``: the all-pairs volume ``(f1/4)^T (f2/4)`` per edge
  at 1/8 resolution, a pyramid of ``num_levels`` levels by 2x2 average pooling over the *target*
  dimensions (the levels of a pixel side by side in one row), and a ``(2r+1)^2`` window lookup of
  all levels (:func:`window_lookup`: a compiled loop on CPU without autograd, else one torch
  gather). Memory ``E * (hw)^2 * 4/3``.
* :class:`OnDemandCorr` -- memory-light (DROID's ``AltCorrBlock`` idea): keeps only per-frame
  feature pyramids (average pooling commutes with the dot product) and computes the dot products of
  the ``(2r+2)^2`` integer neighbours of each lookup on demand. Memory ``E * hw * (2r+2)^2``.
  Slower where the volume is small: at 15x20 features (120x160 images), 24 edges, one thread,
  0.9 s per lookup against 20 ms (it gathers 64 feature vectors of 128 values per pixel and level,
  where the volume's row of a pixel has 392 values), so it is the fallback for large images.

Lookup semantics (DROID's CUDA ``corr_index`` kernel, checked against
``droid_corr_lookup_vectors.pt``): at level ``l`` the coordinate ``p = coords / 2^l`` (pixel
centres at integers, i.e. "align_corners=True"), ``p0 = floor(p)``, ``d = p - p0``; the window
value at offset ``(ix, iy)`` (each in ``-r..r``) is the bilinear interpolation of the volume at
``p + (ix, iy)``, where every integer corner outside the volume contributes zero. Channels are
ordered level-major, then ``ix * (2r+1) + iy`` (x-major), giving ``num_levels * (2r+1)^2`` = 196
channels for DROID's 4 levels, radius 3.

Example:
    >>> f = torch.randn(3, 128, 8, 12)                       # 3 frames
    >>> ii, jj = torch.tensor([0, 1]), torch.tensor([1, 2])
    >>> coords = coords_grid(8, 12).expand(2, 8, 12, 2)
    >>> CorrPyramid.from_frames(f, ii, jj)(coords).shape
    torch.Size([2, 196, 8, 12])
    >>> torch.allclose(OnDemandCorr(f)(coords, ii, jj), CorrPyramid.from_frames(f, ii, jj)(coords), atol=1e-5)
    True
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

CORR_LEVELS = 4  # DROID: 4 pyramid levels
CORR_RADIUS = 3  # DROID: lookup radius 3 -> 7x7 window per level
FEATURE_SCALE = 4.0  # DROID: both feature maps are divided by 4 before the dot product (1/16 overall)
# Memory-light lookup: at most this many float elements in one gathered block (64 Mi floats = 256 MB).
ON_DEMAND_CHUNK_ELEMS = 1 << 26


def corr_channels(num_levels: int = CORR_LEVELS, radius: int = CORR_RADIUS) -> int:
    """Number of channels of a lookup: ``num_levels * (2 radius + 1)^2`` (196 for DROID)."""
    return num_levels * (2 * radius + 1) ** 2


def coords_grid(h: int, w: int, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Pixel coordinates ``(h, w, 2)`` as ``[x, y]`` (same as ``stvo.geom.projective.coords_grid``)."""
    y, x = torch.meshgrid(
        torch.arange(h, dtype=dtype, device=device), torch.arange(w, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([x, y], dim=-1)


def _separable_window(v: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor, mx: torch.Tensor,
                      my: torch.Tensor) -> torch.Tensor:
    """Bilinear ``(2r+1)^2`` windows from the ``(2r+2)^2`` integer corners, along x then y.

    Args:
        v: ``(..., n, n)`` corner values indexed ``[y, x]`` (``n = 2r+2``).
        dx, dy: ``(..., 1)`` fractional parts of the lookup centre.
        mx, my: ``(..., n)`` 1 for corners inside the volume along x / y, 0 outside (an outside
            corner contributes zero whatever its value).
    Returns:
        ``(..., 2r+1, 2r+1)`` indexed ``[ix, iy]``.
    """
    wx0, wx1 = (1 - dx) * mx[..., :-1], dx * mx[..., 1:]  # weights of corners a, a+1 along x
    wy0, wy1 = (1 - dy) * my[..., :-1], dy * my[..., 1:]
    vx = v[..., :-1] * wx0[..., None, :] + v[..., 1:] * wx1[..., None, :]  # (..., n[y], 2r+1[x])
    vy = vx[..., :-1, :] * wy0[..., :, None] + vx[..., 1:, :] * wy1[..., :, None]  # (..., iy, ix)
    return vy.transpose(-1, -2)


def _check_size(h: int, w: int, num_levels: int) -> None:
    need = 2 ** (num_levels - 1)
    if h < need or w < need:
        raise ValueError(f"feature maps of {h}x{w} are too small for a {num_levels}-level correlation pyramid: "
                         f"need at least {need}x{need} (images of at least {8 * need}x{8 * need} pixels)")


def _check_coords(coords: torch.Tensor, num_edges: int, h: int, w: int) -> None:
    if coords.shape != (num_edges, h, w, 2):
        raise ValueError(f"coords must have shape (E, h, w, 2) = {(num_edges, h, w, 2)}, got {tuple(coords.shape)}")


def _compiled_lookup():
    """The compiled lookup (``stvo.net._corr_c``, built with the package), or None when absent."""
    try:
        import stvo.net._corr_c as _corr_c
    except ImportError:
        return None
    return _corr_c


_CORR_C = _compiled_lookup()
# Lookup implementations of window_lookup: "auto" (the compiled loop for float32 CPU tensors when
# it is built, else torch), "c", "torch".
LOOKUP_IMPLS = ("auto", "c", "torch")


def window_lookup(volume: torch.Tensor, sizes: list[tuple[int, int]], coords: torch.Tensor, radius: int,
                  impl: str = "auto") -> torch.Tensor:
    """The ``(2r+1)^2`` bilinear windows of every level.

    DROID's lookup semantics (module docstring). Two implementations with the same float32
    arithmetic, operation for operation, so the same bits:

    * ``"c"``: one C loop over the pixels (``stvo/net/_corr_c.c``): per pixel and level the
      ``(2r+2)^2`` corners, then the two interpolations in local arrays; the pixels split over
      ``torch.get_num_threads()`` threads. 36 edges at 15x20, 4 levels, one thread: 7.3 ms against
      18-23 ms for the torch path (docs/stvo_design.md), whose broadcast temporaries over all
      ``(P, L, 2r+2, 2r+2)`` corners cost more than the arithmetic.
    * ``"torch"``: one gather for all levels with per-level and per-axis indices, bounds and masks
      (``(P, L, 2r+2)``), the bilinear weights applied separably (along x, then y:
      :func:`_separable_window`), an out-of-volume corner weighted 0. Any device and dtype.

    ``"auto"`` takes the C loop for float32 CPU tensors when the extension is built and no gradient
    is needed (the loop has no backward pass: training's lookups with autograd run in torch), else
    torch.

    Args:
        volume: ``(P, S)`` the levels of each lookup pixel side by side (level ``l`` is
            ``volume[:, off_l:off_l + h_l*w_l]``, row-major ``(h_l, w_l)``).
        sizes: ``[(h_l, w_l)]`` per level.
        coords: ``(P, 2)`` lookup centres (x, y) at level 0.
        radius: lookup radius ``r``.
        impl: one of :data:`LOOKUP_IMPLS`.
    Returns:
        ``(P, L, 2r+1, 2r+1)`` windows, indexed ``[level, ix, iy]`` (DROID's channel order
        ``ix * (2r+1) + iy`` after flattening).
    """
    if impl not in LOOKUP_IMPLS:
        raise ValueError(f"impl must be one of {LOOKUP_IMPLS}, got '{impl}'")
    usable = (volume.device.type == "cpu" and coords.device.type == "cpu" and volume.dtype == torch.float32
              and coords.dtype == torch.float32
              and not (torch.is_grad_enabled() and (volume.requires_grad or coords.requires_grad)))
    if impl == "c" and (_CORR_C is None or not usable):
        raise ValueError("the compiled lookup needs the built extension stvo.net._corr_c and float32 CPU tensors "
                         "without autograd")
    if impl == "c" or (impl == "auto" and _CORR_C is not None and usable):
        return _window_lookup_c(volume, sizes, coords, radius)
    return _window_lookup_torch(volume, sizes, coords, radius)


# Fewest lookup pixels per thread of the compiled lookup (below it one thread: a thread's start-up
# costs more than the loop saves; one pixel's 4 levels take about 0.2 us).
C_LOOKUP_MIN_PIXELS_PER_THREAD = 2048
_C_POOL: list = []  # [ThreadPoolExecutor, its size], made on first use


def _c_pool(threads: int):
    """A thread pool of ``threads`` workers for the compiled lookup (the loop releases the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    if not _C_POOL or _C_POOL[1] != threads:
        if _C_POOL:
            _C_POOL[0].shutdown(wait=True)
        _C_POOL[:] = [ThreadPoolExecutor(max_workers=threads, thread_name_prefix="corr-lookup"), threads]
    return _C_POOL[0]


def _window_lookup_c(volume: torch.Tensor, sizes: list[tuple[int, int]], coords: torch.Tensor, radius: int) -> torch.Tensor:
    """:func:`window_lookup` by the compiled loop (float32 CPU tensors), the pixels split over
    ``torch.get_num_threads()`` threads (each pixel's windows are independent: the same bits)."""
    p_n, k, lv = coords.shape[0], 2 * radius + 1, len(sizes)
    vol = volume.detach().contiguous().numpy()
    xy = coords.detach().contiguous().numpy()
    out = torch.empty(p_n, lv, k, k, dtype=torch.float32)
    out_np = out.numpy().reshape(p_n, lv * k * k)
    size_arr = np.asarray(sizes, np.int64).reshape(lv, 2)
    threads = min(torch.get_num_threads(), p_n // C_LOOKUP_MIN_PIXELS_PER_THREAD)

    def run(a: int, b: int) -> None:
        _CORR_C.window_lookup(vol[a:b], xy[a:b], size_arr, b - a, vol.shape[1], lv, int(radius), out_np[a:b])

    if threads <= 1:
        run(0, p_n)
        return out
    bounds = [p_n * t // threads for t in range(threads + 1)]
    for f in [_c_pool(threads).submit(run, a, b) for a, b in zip(bounds[:-1], bounds[1:])]:
        f.result()
    return out


def _window_lookup_torch(volume: torch.Tensor, sizes: list[tuple[int, int]], coords: torch.Tensor, radius: int) -> torch.Tensor:
    """:func:`window_lookup` in torch (any device and dtype)."""
    p_n, dev, dt = coords.shape[0], coords.device, coords.dtype
    n = 2 * radius + 2
    lv = len(sizes)
    hl = torch.tensor([s[0] for s in sizes], device=dev)
    wl = torch.tensor([s[1] for s in sizes], device=dev)
    off = torch.cumsum(hl * wl, 0) - hl * wl
    scale = torch.tensor([2.0 ** -k for k in range(lv)], device=dev, dtype=dt)  # exact: powers of two
    c = coords[:, None, :] * scale[None, :, None]  # (P, L, 2)
    p0 = torch.floor(c)
    frac = c - p0
    ar = torch.arange(n, device=dev)
    first = p0.long() - radius
    xs = first[..., 0:1] + ar  # (P, L, n) corner columns
    ys = first[..., 1:2] + ar  # (P, L, n) corner rows
    mx = ((xs >= 0) & (xs < wl[:, None])).to(dt)
    my = ((ys >= 0) & (ys < hl[:, None])).to(dt)
    xs = torch.minimum(xs.clamp(min=0), (wl - 1)[:, None])
    ys = torch.minimum(ys.clamp(min=0), (hl - 1)[:, None])
    idx = (ys * wl[:, None] + off[:, None])[..., :, None] + xs[..., None, :]  # (P, L, n[y], n[x])
    v = torch.gather(volume, 1, idx.reshape(p_n, lv * n * n)).view(p_n, lv, n, n)
    return _separable_window(v, frac[..., 0:1], frac[..., 1:2], mx, my)


class CorrPyramid:
    """DROID's all-pairs correlation pyramid for a set of edges.

    The levels of each source pixel are stored side by side in one ``(E*h*w, S)`` tensor
    (``S = sum_l h_l w_l``), so that a lookup is one gather (:func:`window_lookup`).

    Args:
        fmap1: ``(E, D, h, w)`` source features of each edge.
        fmap2: ``(E, D, h, w)`` target features of each edge.
        num_levels: pyramid levels.
        radius: lookup radius.
    """

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, num_levels: int = CORR_LEVELS, radius: int = CORR_RADIUS):
        if fmap1.shape != fmap2.shape or fmap1.dim() != 4:
            raise ValueError(f"fmap1 and fmap2 must both be (E, D, h, w), got {tuple(fmap1.shape)}, {tuple(fmap2.shape)}")
        self.num_levels = num_levels
        self.radius = radius
        e, d, h, w = fmap1.shape
        _check_size(h, w, num_levels)
        self.shape = (e, h, w)
        f1 = fmap1.reshape(e, d, h * w) / FEATURE_SCALE
        f2 = fmap2.reshape(e, d, h * w) / FEATURE_SCALE
        corr = torch.matmul(f1.transpose(1, 2), f2).reshape(e * h * w, 1, h, w)
        levels: list[torch.Tensor] = []
        self.sizes: list[tuple[int, int]] = []  # (h_l, w_l) per level
        for level in range(num_levels):
            levels.append(corr.reshape(e * h * w, -1))
            self.sizes.append(tuple(corr.shape[-2:]))
            if level + 1 < num_levels:
                corr = F.avg_pool2d(corr, 2, stride=2)
        self.volume = torch.cat(levels, dim=1)  # (E*h*w, S)

    @classmethod
    def from_volume(cls, volume: torch.Tensor, sizes: list[tuple[int, int]], shape: tuple[int, int, int],
                    num_levels: int, radius: int) -> "CorrPyramid":
        """A pyramid from its stored ``volume`` ``(E*h*w, S)`` (levels side by side), sizes ``(h_l, w_l)``, shape ``(E, h, w)``."""
        obj = cls.__new__(cls)
        obj.volume, obj.sizes, obj.shape, obj.num_levels, obj.radius = volume, list(sizes), shape, num_levels, radius
        return obj

    @classmethod
    def from_frames(cls, fmaps: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, **kwargs) -> "CorrPyramid":
        """Pyramid for edges ``ii -> jj`` of per-frame features ``fmaps (N, D, h, w)``."""
        return cls(fmaps[ii], fmaps[jj], **kwargs)

    @classmethod
    def from_levels(cls, levels: list[torch.Tensor], sizes: list[tuple[int, int]], shape: tuple[int, int, int],
                    num_levels: int, radius: int) -> "CorrPyramid":
        """A pyramid from already computed levels (each ``(E*h*w, h_l*w_l)``, sizes ``(h_l, w_l)``, shape ``(E, h, w)``)."""
        return cls.from_volume(torch.cat(levels, dim=1), sizes, shape, num_levels, radius)

    @property
    def levels(self) -> list[torch.Tensor]:
        """The levels ``[(E*h*w, h_l*w_l)]`` (views of :attr:`volume`)."""
        out, start = [], 0
        for hl, wl in self.sizes:
            out.append(self.volume[:, start:start + hl * wl])
            start += hl * wl
        return out

    def __len__(self) -> int:
        return self.shape[0]

    def select(self, index: torch.Tensor) -> "CorrPyramid":
        """The pyramid of a subset / reordering of the edges (``index (K,)`` long or ``(E,)`` bool)."""
        e, h, w = self.shape
        vol = self.volume.view(e, h * w, -1)[index]
        return CorrPyramid.from_volume(vol.reshape(-1, vol.shape[-1]), self.sizes, (vol.shape[0], h, w),
                                       self.num_levels, self.radius)

    @staticmethod
    def cat(pyramids: list["CorrPyramid"]) -> "CorrPyramid":
        """Concatenate edge sets (DROID's frontend appends the volumes of new edges)."""
        p0 = pyramids[0]
        e = sum(p.shape[0] for p in pyramids)
        return CorrPyramid.from_volume(torch.cat([p.volume for p in pyramids]), p0.sizes, (e, *p0.shape[1:]),
                                       p0.num_levels, p0.radius)

    def __call__(self, coords: torch.Tensor, memory_format: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
        """Look up the windows.

        Args:
            coords: ``(E, h, w, 2)`` lookup positions (x, y) in the target frame at 1/8 resolution.
            memory_format: of the result; ``torch.channels_last`` returns the lookup's own layout
                without a copy (the input of a channels-last convolution).
        Returns:
            ``(E, num_levels * (2r+1)^2, h, w)``.
        """
        e, h, w = self.shape
        _check_coords(coords, e, h, w)
        win = window_lookup(self.volume, self.sizes, coords.reshape(e * h * w, 2).to(self.volume.dtype), self.radius)
        corr = win.reshape(e, h, w, -1).permute(0, 3, 1, 2)  # channels-last layout
        return corr.contiguous(memory_format=memory_format)


class OnDemandCorr:
    """Memory-light correlation lookup: same values as :class:`CorrPyramid`, no ``(hw)^2`` volume.

    Keeps per-frame feature pyramids (``avg_pool2d`` of the features, since pooling the volume over
    the target dimensions equals the dot product with pooled target features) and evaluates only the
    ``(2r+2)^2`` integer neighbours of each lookup, in chunks of at most ``chunk_elems`` floats.

    Args:
        fmaps: ``(N, D, h, w)`` features of all frames (sources and targets).
        num_levels: pyramid levels.
        radius: lookup radius.
        chunk_elems: memory bound of one gathered block (floats).
    """

    def __init__(self, fmaps: torch.Tensor, num_levels: int = CORR_LEVELS, radius: int = CORR_RADIUS,
                 chunk_elems: int = ON_DEMAND_CHUNK_ELEMS):
        if fmaps.dim() != 4:
            raise ValueError(f"fmaps must be (N, D, h, w), got {tuple(fmaps.shape)}")
        self.num_levels = num_levels
        self.radius = radius
        self.chunk_elems = int(chunk_elems)
        n, d, h, w = fmaps.shape
        _check_size(h, w, num_levels)
        self.shape = (n, d, h, w)
        f = fmaps / FEATURE_SCALE
        self.fmap1 = f.permute(0, 2, 3, 1).reshape(n, h * w, d)  # (N, hw, D)
        self.levels: list[torch.Tensor] = []  # each (N * h_l * w_l, D)
        self.sizes: list[tuple[int, int]] = []
        for level in range(num_levels):
            self.levels.append(f.permute(0, 2, 3, 1).reshape(-1, d))
            self.sizes.append(tuple(f.shape[-2:]))
            if level + 1 < num_levels:
                f = F.avg_pool2d(f, 2, stride=2)

    def __call__(self, coords: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor) -> torch.Tensor:
        """Look up the windows of edges ``ii -> jj``.

        Args:
            coords: ``(E, h, w, 2)`` lookup positions (x, y) in frame ``jj`` at 1/8 resolution.
            ii, jj: ``(E,)`` source / target frame indices into ``fmaps``.
        Returns:
            ``(E, num_levels * (2r+1)^2, h, w)``.
        """
        n, d, h, w = self.shape
        e = ii.shape[0]
        _check_coords(coords, e, h, w)
        hw = h * w
        k = (2 * self.radius + 2) ** 2
        flat = coords.reshape(e * hw, 2)
        # pixel p of edge e: source feature row ii[e] * hw + p, target frame jj[e]
        pix = torch.arange(hw, device=coords.device)
        src_rows = (ii.to(coords.device)[:, None] * hw + pix[None]).reshape(-1)  # (P,)
        frame = jj.to(coords.device)[:, None].expand(e, hw).reshape(-1)  # (P,)
        f1_all = self.fmap1.reshape(n * hw, d)
        nc = 2 * self.radius + 2
        chunk = max(1, self.chunk_elems // (k * d))
        ar = torch.arange(nc, device=coords.device)
        out = []
        for level, (vol, (hl, wl)) in enumerate(zip(self.levels, self.sizes)):
            c = flat / 2**level
            p0 = torch.floor(c)
            first = p0.long() - self.radius
            xs, ys = first[:, 0:1] + ar, first[:, 1:2] + ar  # (P, n) corner columns / rows
            mx = ((xs >= 0) & (xs < wl)).to(vol.dtype)
            my = ((ys >= 0) & (ys < hl)).to(vol.dtype)
            cell = ys.clamp(0, hl - 1)[:, :, None] * wl + xs.clamp(0, wl - 1)[:, None, :]  # (P, n[y], n[x])
            rows = frame[:, None] * (hl * wl) + cell.reshape(-1, k)  # (P, K)
            vals = []
            for start in range(0, rows.shape[0], chunk):  # memory chunks over pixels, not edges
                sl = slice(start, start + chunk)
                f2 = vol[rows[sl]]  # (p, K, D)
                f1 = f1_all[src_rows[sl]].unsqueeze(-1)  # (p, D, 1)
                vals.append(torch.bmm(f2, f1).squeeze(-1))
            v = torch.cat(vals, 0).view(-1, nc, nc)
            frac = (c - p0).to(vol.dtype)
            win = _separable_window(v, frac[:, 0:1], frac[:, 1:2], mx, my)
            out.append(win.reshape(v.shape[0], -1))
        corr = torch.cat(out, dim=1)
        return corr.view(e, h, w, -1).permute(0, 3, 1, 2).contiguous()
