"""DROID's update operator pieces: encoders, ConvGRU with global gate, heads, graph aggregation.

Parameter names and shapes match ``droid_state_dict_keys.txt`` (prefix ``update.``): the
``nn.Sequential`` indices (``corr_encoder.0/.2``, ``delta.0/.2``, ``agg.eta.0``, ...) are DROID's.
The module :class:`UpdateBlock` holds them; :class:`stvo.net.stvonet.STVONet` wires the forward
(with the optional TPM / SAM in between), so each class here has one job.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

HIDDEN_DIM = 128  # DROID: GRU hidden state (cnet's first 128 channels)
CONTEXT_DIM = 128  # DROID: context input (cnet's last 128 channels)
CORR_FEATURE_DIM = 128  # DROID: corr encoder output
FLOW_FEATURE_DIM = 64  # DROID: flow encoder output
MOTION_INPUT_DIM = 4  # DROID: [coords1 - coords0, target - coords1]
MOTION_CLAMP = 64.0  # DROID: motion input clamped to +-64 (1/8 px)
GRAD_CLIP = 0.01  # DROID: GradientClip zeroes gradient entries with |g| > 0.01 (and NaNs)
ETA_SCALE = 0.01  # DROID: eta = 0.01 * softplus(conv(...))
UPSAMPLE_FACTOR = 8  # 1/8 feature maps -> full resolution
UPMASK_DIM = UPSAMPLE_FACTOR * UPSAMPLE_FACTOR * 9  # DROID: 8*8 sub-pixels x 3x3 neighbours = 576


def cat_features(tensors, dim: int = 1) -> torch.Tensor:
    """``torch.cat`` of feature maps that go into a convolution, in the convolution's dtype and layout.

    Under ``torch.autocast`` every floating tensor is cast to the autocast dtype first (the
    convolution would cast the float32 result to it anyway, so the values are the same), and when
    one of the 4-d inputs is channels-last (a convolution output with channels-last weights) all
    are made channels-last. A concatenation of mixed dtypes or memory formats takes PyTorch's slow
    element-wise path: 24 edges of (128 + 128 + 64, 15, 20) maps, one thread, measured 6.0 ms
    mixed (float32 NCHW + bfloat16 channels-last) against 0.18 ms all bfloat16 channels-last.
    Without autocast and with NCHW inputs it is ``torch.cat`` itself.

    Args:
        tensors: ``(E, C_k, h, w)`` maps (any sequence).
        dim: concatenation dimension.
    Returns:
        ``(E, sum C_k, h, w)``.
    """
    tensors = list(tensors)
    dev = tensors[0].device.type
    if torch.is_autocast_enabled(dev):
        dt = torch.get_autocast_dtype(dev)
        tensors = [t.to(dt) if t.is_floating_point() else t for t in tensors]
    cl = torch.channels_last
    if any(t.dim() == 4 and not t.is_contiguous() and t.is_contiguous(memory_format=cl) for t in tensors):
        tensors = [t.contiguous(memory_format=cl) if t.dim() == 4 else t for t in tensors]
    return torch.cat(tensors, dim)


class _GradientClipFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):  # noqa: D401 - identity
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        bad = torch.isnan(grad) | (grad.abs() > GRAD_CLIP)
        return torch.where(bad, torch.zeros_like(grad), grad)


class GradientClip(nn.Module):
    """Identity forward; backward zeroes gradient entries that are NaN or larger than ``GRAD_CLIP``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _GradientClipFn.apply(x)


class ConvGRU(nn.Module):
    """DROID's convolutional GRU with a global (image-mean) gate.

    ``glo = mean_hw(sigmoid(w(h)) * h)`` is added through 1x1 convolutions to the ``z``, ``r`` and
    ``q`` pre-activations.

    Args:
        h_planes: hidden channels (128).
        i_planes: input channels (DROID: 128 context + 128 corr + 64 flow = 320).
    """

    def __init__(self, h_planes: int = HIDDEN_DIM, i_planes: int = CONTEXT_DIM + CORR_FEATURE_DIM + FLOW_FEATURE_DIM):
        super().__init__()
        self.convz = nn.Conv2d(h_planes + i_planes, h_planes, 3, padding=1)
        self.convr = nn.Conv2d(h_planes + i_planes, h_planes, 3, padding=1)
        self.convq = nn.Conv2d(h_planes + i_planes, h_planes, 3, padding=1)
        self.w = nn.Conv2d(h_planes, h_planes, 1, padding=0)
        self.convz_glo = nn.Conv2d(h_planes, h_planes, 1, padding=0)
        self.convr_glo = nn.Conv2d(h_planes, h_planes, 1, padding=0)
        self.convq_glo = nn.Conv2d(h_planes, h_planes, 1, padding=0)

    def forward(self, h: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        """One GRU step.

        Args:
            h: ``(E, 128, h, w)`` hidden state.
            inputs: tensors ``(E, C_k, h, w)`` concatenated into the 320 input channels.
        Returns:
            ``(E, 128, h, w)`` new hidden state.
        """
        # Under autocast the gates are bfloat16 and ``h`` float32: the products are written with
        # explicit casts to h's dtype, the values of type promotion (a bfloat16 value is exact in
        # float32), which skips PyTorch's slow mixed-dtype element-wise path (24 edges at 15x20,
        # one thread: the last line 13.3 ms promoted, 2.9 ms cast).
        x = cat_features(inputs, dim=1)
        if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
            h = h.contiguous(memory_format=torch.channels_last)  # the element-wise ops below in one layout
        hx = cat_features([h, x], dim=1)
        dt = h.dtype
        glo = (torch.sigmoid(self.w(h)).to(dt) * h).mean(dim=(2, 3), keepdim=True)
        z = torch.sigmoid(self.convz(hx) + self.convz_glo(glo))
        r = torch.sigmoid(self.convr(hx) + self.convr_glo(glo))
        q = torch.tanh(self.convq(cat_features([r.to(dt) * h, x], dim=1)) + self.convq_glo(glo))
        return (1 - z).to(dt) * h + (z * q).to(dt)

    def _shared_weights(self, dtype: torch.dtype, memory_format: torch.memory_format) -> dict[str, torch.Tensor]:
        """The gate convolutions' weights split by input (cached per dtype / layout and parameter version).

        ``c``: the context's share of z, r, q ``(384, 128, 3, 3)`` with the three biases; ``m``: the
        motion and flow features' share ``(384, 192, 3, 3)``; ``h_zr``: the hidden state's share of
        z and r ``(256, 128, 3, 3)``; ``q_h``: q's share of ``r * h`` ``(128, 128, 3, 3)``.
        """
        convs = (self.convz, self.convr, self.convq)
        version = tuple(p._version for c in convs for p in (c.weight, c.bias)) + tuple(id(p) for c in convs for p in (c.weight, c.bias))
        cache = self.__dict__.setdefault("_shared_cache", {})
        key = (dtype, memory_format)
        hit = cache.get(key)
        if hit is not None and hit[0] == version:
            return hit[1]
        hd = self.convz.out_channels
        ws = [c.weight for c in convs]
        out = {
            "c": torch.cat([w[:, hd:2 * hd] for w in ws]),
            "c_bias": torch.cat([c.bias for c in convs]),
            "m": torch.cat([w[:, 2 * hd:] for w in ws]),
            "h_zr": torch.cat([w[:, :hd] for w in ws[:2]]),
            "q_h": ws[2][:, :hd],
        }
        out = {k: (v.to(dtype).contiguous(memory_format=memory_format) if v.dim() == 4 else v.to(dtype)).detach()
               for k, v in out.items()}
        cache[key] = (version, out)
        return out

    def forward_shared(self, h: torch.Tensor, ctx: torch.Tensor, group: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        """``forward(h, ctx[group], *inputs)`` (the same function, float rounding apart), with the
        context's share of the three gate convolutions computed once per source frame.

        DROID's context input is the source frame's (every edge of a source carries the same
        map), so a gate convolution over ``[h, ctx, features]`` is the sum of convolutions over
        each part, and the context's part is per source: 29 % fewer multiply-adds per edge
        (1.11 M against 1.55 M per pixel), plus 0.44 M per source. Inference only (the weights are
        cached detached): :meth:`forward` is the training path.

        Args:
            h: ``(E, 128, h, w)`` hidden state.
            ctx: ``(U, 128, h, w)`` context of each source frame.
            group: ``(E,)`` long, the source of each edge in ``[0, U)``.
            inputs: the other input maps ``(E, C_k, h, w)`` (192 channels: corr / motion feature, flow feature).
        Returns:
            ``(E, 128, h, w)`` new hidden state.
        """
        x = cat_features(inputs, dim=1)
        cl = x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last)
        if cl:
            h = h.contiguous(memory_format=torch.channels_last)
        dev = x.device.type
        wdt = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else self.convz.weight.dtype
        w = self._shared_weights(wdt, torch.channels_last if cl else torch.contiguous_format)
        hd = self.convz.out_channels
        dt = h.dtype
        glo = (torch.sigmoid(self.w(h)).to(dt) * h).mean(dim=(2, 3), keepdim=True)
        pre = F.conv2d(ctx.to(wdt), w["c"], w["c_bias"], padding=1)[group] + F.conv2d(x.to(wdt), w["m"], padding=1)
        zr = pre[:, :2 * hd] + F.conv2d(h.to(wdt), w["h_zr"], padding=1)
        z = torch.sigmoid(zr[:, :hd] + self.convz_glo(glo))
        r = torch.sigmoid(zr[:, hd:] + self.convr_glo(glo))
        q = torch.tanh(pre[:, 2 * hd:] + F.conv2d((r.to(dt) * h).to(wdt), w["q_h"], padding=1) + self.convq_glo(glo))
        return (1 - z).to(dt) * h + (z * q).to(dt)


def scatter_mean(x: torch.Tensor, index: torch.Tensor, num: int) -> torch.Tensor:
    """Mean of the rows of ``x`` sharing an index (vectorised ``index_add``).

    Deterministic on CPU (rows are added in order). On CUDA ``index_add`` adds with atomics: the
    summation order, hence the last bits, can change from run to run unless
    ``torch.use_deterministic_algorithms(True)`` is set. Kept over a one-hot matmul (as in
    :func:`stvo.geom.ba.scatter_sum`): on CPU at VO sizes (40 edges, 10 sources, 128x30x40) it
    measured 25 ms vs 38 ms, and a NaN / inf row stays in its own group (0 * inf = NaN would not).

    Args:
        x: ``(E, ...)``.
        index: ``(E,)`` long in ``[0, num)``.
        num: number of groups.
    Returns:
        ``(num, ...)``; groups without rows are zero.
    """
    out = x.new_zeros((num, *x.shape[1:])).index_add(0, index, x)
    count = torch.zeros(num, dtype=x.dtype, device=x.device).index_add(0, index, torch.ones_like(index, dtype=x.dtype))
    return out / count.clamp(min=1).view(num, *([1] * (x.dim() - 1)))


class GraphAgg(nn.Module):
    """DROID's graph aggregation: per-source-frame damping ``eta`` and convex-upsampling mask.

    conv3x3 + relu per edge, mean over the edges sharing the source frame, conv3x3 + relu, then
    ``eta = 0.01 * softplus(conv3x3 -> 1)`` and ``upmask = conv1x1 -> 576``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(HIDDEN_DIM, HIDDEN_DIM, 3, padding=1)
        self.conv2 = nn.Conv2d(HIDDEN_DIM, HIDDEN_DIM, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.eta = nn.Sequential(nn.Conv2d(HIDDEN_DIM, 1, 3, padding=1), GradientClip(), nn.Softplus())
        self.upmask = nn.Sequential(nn.Conv2d(HIDDEN_DIM, UPMASK_DIM, 1, padding=0))

    def forward(self, net: torch.Tensor, group: torch.Tensor, num_groups: int):
        """Aggregate edges into frames.

        Args:
            net: ``(E, 128, h, w)`` hidden states.
            group: ``(E,)`` index of each edge's source frame among the ``num_groups`` sources.
            num_groups: number of distinct source frames ``U``.
        Returns:
            ``eta (U, h, w)``, ``upmask (U, 576, h, w)``.
        """
        x = self.relu(self.conv1(net))
        x = scatter_mean(x, group, num_groups)
        x = self.relu(self.conv2(x))
        eta = ETA_SCALE * self.eta(x).squeeze(1)
        return eta, self.upmask(x)


def _head(out_dim: int, sigmoid: bool) -> nn.Sequential:
    layers = [nn.Conv2d(HIDDEN_DIM, HIDDEN_DIM, 3, padding=1), nn.ReLU(inplace=True),
              nn.Conv2d(HIDDEN_DIM, out_dim, 3, padding=1), GradientClip()]
    if sigmoid:
        layers.append(nn.Sigmoid())
    return nn.Sequential(*layers)


class UpdateBlock(nn.Module):
    """Container of DROID's update operator modules (names = DROID's ``update.*`` keys).

    Attributes:
        corr_encoder: conv1x1 196->128, relu, conv3x3 128->128, relu.
        flow_encoder: conv7x7 4->128, relu, conv3x3 128->64, relu.
        gru: :class:`ConvGRU` (hidden 128, input 320).
        delta: flow revision head (conv3x3, relu, conv3x3 -> 2, gradient clip).
        weight: confidence head (same, then sigmoid).
        agg: :class:`GraphAgg`.
    """

    def __init__(self, corr_channels: int = 196) -> None:
        super().__init__()
        self.corr_encoder = nn.Sequential(
            nn.Conv2d(corr_channels, CORR_FEATURE_DIM, 1, padding=0), nn.ReLU(inplace=True),
            nn.Conv2d(CORR_FEATURE_DIM, CORR_FEATURE_DIM, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.flow_encoder = nn.Sequential(
            nn.Conv2d(MOTION_INPUT_DIM, 128, 7, padding=3), nn.ReLU(inplace=True),
            nn.Conv2d(128, FLOW_FEATURE_DIM, 3, padding=1), nn.ReLU(inplace=True),
        )
        self.weight = _head(2, sigmoid=True)
        self.delta = _head(2, sigmoid=False)
        self.gru = ConvGRU(HIDDEN_DIM, CONTEXT_DIM + CORR_FEATURE_DIM + FLOW_FEATURE_DIM)
        self.agg = GraphAgg()
