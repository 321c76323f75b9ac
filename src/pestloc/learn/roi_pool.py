"""RoIAlign as two small matrix products, for training on a CPU; needs the ``torch`` extra.

torchvision's CPU ``roi_align`` runs its backward pass on one thread, one
sample point at a time: on the 2-core machine it took about a third of a
`lite` training step (``benchmarks/bench_training.py``). With a fixed
sampling ratio the sample grid of a region is separable, and so is the
bilinear weight of every sample: the pooled bin ``(p, q)`` of region ``k`` is

    out[k, c, p, q] = sum_h sum_w Ay[k, p, h] * F[n_k, c, h, w] * Ax[k, q, w]

where ``Ay[k, p, h]`` is the mean, over the bin's ``s`` sample rows, of
their bilinear weights on feature row ``h`` (two non-zeros per sample), and
likewise ``Ax`` for the columns. Two batched matrix products give the
forward pass, and autograd gives a backward pass that is two more, all on
every core.

The weights follow ``roi_align``'s own rules, so the output is the same up
to float rounding (``tests/test_roi_pool.py`` checks values and gradients
against torchvision): a sample beyond ``[-1, size]`` on either axis counts
as zero, one in ``[-1, 0)`` is read at 0, one past ``size - 1`` at
``size - 1``; with ``aligned=False`` a region is at least one feature pixel
wide. No gradient flows into the boxes (as in ``roi_align``).

`SeparableMultiScaleRoIAlign` is torchvision's ``MultiScaleRoIAlign`` with
this pooling in training mode; in evaluation mode, and while tracing for the
ONNX export, it is torchvision's own, so inference, the exported graph and
the torch-vs-ONNX agreement do not change.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torchvision.ops import MultiScaleRoIAlign
from torchvision.ops.poolers import LevelMapper

_MAX_CHUNK_ELEMENTS = 1 << 22          # bound on one batch's gathered windows (regions x rows x cols x channels)


def _axis_samples(start: Tensor, extent: Tensor, bins: int, sampling_ratio: int, size: int):
    """Bilinear taps of each bin's samples along one feature axis, by ``roi_align``'s rules.

    Returns (low, high) indices and their weights, each (K, bins * sampling_ratio); a sample
    beyond ``[-1, size]`` has zero weights.
    """
    step = extent / bins                                                      # (K,)
    idx = torch.arange(bins * sampling_ratio, dtype=start.dtype, device=start.device)
    bin_of, sub = torch.div(idx, sampling_ratio, rounding_mode="floor"), torch.remainder(idx, sampling_ratio)
    pos = start[:, None] + step[:, None] * (bin_of[None] + (sub[None] + 0.5) / sampling_ratio)
    inside = ((pos >= -1.0) & (pos <= size)).to(pos.dtype)
    pos = pos.clamp(min=0.0)
    low = pos.floor().long()
    at_end = low >= size - 1
    low = torch.where(at_end, torch.full_like(low, size - 1), low)
    high = torch.where(at_end, low, low + 1)
    frac = torch.where(at_end, torch.zeros_like(pos), pos - low.to(pos.dtype))
    return low, high, (1.0 - frac) * inside, frac * inside


def _window(low: Tensor, high: Tensor, w_low: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """(K,) first feature index and span of the taps each region's samples use (span >= 1)."""
    used = w_low > 0                                          # the sample lies inside (its low weight is > 0)
    first = torch.where(used, low, torch.full_like(low, size)).min(dim=1).values
    last = torch.where(used, high, torch.full_like(high, -1)).max(dim=1).values
    none = last < first
    first = torch.where(none, torch.zeros_like(first), first)
    span = torch.where(none, torch.ones_like(first), last - first + 1)
    return first, span


def _bucket(span: Tensor, size: int) -> Tensor:
    """Window sizes: the span rounded up to a power of two, at most `size`."""
    return torch.clamp(2 ** torch.ceil(torch.log2(span.clamp(min=1).double())).long(), max=size)


def _local_weights(low, high, w_low, w_high, first, width, bins, sampling_ratio) -> Tensor:
    """(k, bins, width) mean tap weights of each bin on a window starting at `first`."""
    lo = (low - first[:, None]).clamp(0, width - 1)
    hi = (high - first[:, None]).clamp(0, width - 1)
    w = torch.zeros(low.shape[0], low.shape[1], width, dtype=w_low.dtype, device=w_low.device)
    w.scatter_add_(2, lo[..., None], w_low[..., None])
    w.scatter_add_(2, hi[..., None], w_high[..., None])
    return w.view(low.shape[0], bins, sampling_ratio, width).mean(dim=2)


def roi_align_separable(features: Tensor, rois: Tensor, output_size: tuple[int, int], spatial_scale: float,
                        sampling_ratio: int, aligned: bool = False) -> Tensor:
    """RoIAlign of `rois` on `features` by separable bilinear weights.

    Each region reads only the window of the map that its samples touch
    (rounded up to a power of two per axis, so that regions of similar size
    share one batched product): the cost follows the regions' own sizes,
    not the map's.

    Parameters
    ----------
    features : (N, C, H, W) float tensor
        One feature map per image.
    rois : (K, 5) float tensor
        ``(image index, x1, y1, x2, y2)`` in the input image's pixels.
    output_size : (int, int)
        ``(height, width)`` of the pooled grid.
    spatial_scale : float
        Feature pixels per input pixel (1 / stride).
    sampling_ratio : int
        Samples per bin along each axis; must be > 0 (the adaptive count of
        ``roi_align``'s ``-1`` is not separable into one fixed grid).
    aligned : bool
        ``roi_align``'s half-pixel offset.

    Returns
    -------
    (K, C, output_size[0], output_size[1]) tensor, as ``torchvision.ops.roi_align``.
    """
    if sampling_ratio <= 0:
        raise ValueError(f"`sampling_ratio` must be > 0 for the separable RoIAlign, got {sampling_ratio}")
    if features.ndim != 4 or rois.ndim != 2 or rois.shape[1] != 5:
        raise ValueError(f"expected (N, C, H, W) features and (K, 5) rois, got {tuple(features.shape)} "
                         f"and {tuple(rois.shape)}")
    ph, pw = int(output_size[0]), int(output_size[1])
    n_img, channels, height, width = features.shape
    n_roi = rois.shape[0]
    if n_roi == 0:
        return features.new_zeros((0, channels, ph, pw))
    r = rois.detach().to(features.dtype)
    offset = 0.5 if aligned else 0.0
    x0, y0 = r[:, 1] * spatial_scale - offset, r[:, 2] * spatial_scale - offset
    wdt, hgt = r[:, 3] * spatial_scale - offset - x0, r[:, 4] * spatial_scale - offset - y0
    if not aligned:
        wdt, hgt = wdt.clamp(min=1.0), hgt.clamp(min=1.0)
    ty = _axis_samples(y0, hgt, ph, sampling_ratio, height)
    tx = _axis_samples(x0, wdt, pw, sampling_ratio, width)
    fy, sy = _window(ty[0], ty[1], ty[2], height)
    fx, sx = _window(tx[0], tx[1], tx[2], width)
    by, bx = _bucket(sy, height), _bucket(sx, width)
    fy, fx = torch.minimum(fy, height - by), torch.minimum(fx, width - bx)   # windows inside the map
    flat = features.permute(0, 2, 3, 1).reshape(n_img * height * width, channels)
    image_of = r[:, 0].long()
    pieces, where = [], []
    keys = by * (width + 1) + bx
    for key in torch.unique(keys).tolist():
        lh, lw = int(key // (width + 1)), int(key % (width + 1))
        sel = torch.nonzero(keys == key).flatten()
        chunk = max(1, _MAX_CHUNK_ELEMENTS // (lh * lw * channels + ph * lw * channels))
        for s in range(0, sel.numel(), chunk):
            ks = sel[s:s + chunk]
            kn = ks.numel()
            rows = fy[ks, None] + torch.arange(lh, device=features.device)          # (kn, lh)
            cols = fx[ks, None] + torch.arange(lw, device=features.device)          # (kn, lw)
            idx = (image_of[ks, None, None] * height + rows[:, :, None]) * width + cols[:, None, :]
            win = flat.index_select(0, idx.reshape(-1)).view(kn, lh, lw * channels)
            a_y = _local_weights(ty[0][ks], ty[1][ks], ty[2][ks], ty[3][ks], fy[ks], lh, ph, sampling_ratio)
            a_x = _local_weights(tx[0][ks], tx[1][ks], tx[2][ks], tx[3][ks], fx[ks], lw, pw, sampling_ratio)
            t = torch.bmm(a_y, win).view(kn, ph, lw, channels).permute(0, 2, 1, 3).reshape(kn, lw, ph * channels)
            pooled = torch.bmm(a_x, t).view(kn, pw, ph, channels).permute(0, 3, 2, 1)
            pieces.append(pooled)
            where.append(ks)
    out = features.new_zeros((n_roi, channels, ph, pw))
    return out.index_copy(0, torch.cat(where), torch.cat(pieces))


class SeparableMultiScaleRoIAlign(MultiScaleRoIAlign):
    """``MultiScaleRoIAlign`` whose training-mode pooling is `roi_align_separable`.

    ``separable = False`` (`set_separable`) gives torchvision's pooling in training too.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.separable = True

    def _levels_setup(self, feats: list[Tensor], image_shapes: list[tuple[int, int]]) -> None:
        # The FPN paper's level rule as torchvision sets it up: each map's scale is the power of two
        # nearest its height over the tallest input image's.
        tallest = max(s[0] for s in image_shapes)
        scales = [2.0 ** round(math.log2(f.shape[-2] / tallest)) for f in feats]
        self.scales = scales
        self.map_levels = LevelMapper(int(-math.log2(scales[0])), int(-math.log2(scales[-1])),
                                      canonical_scale=self.canonical_scale, canonical_level=self.canonical_level)

    def forward(self, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]) -> Tensor:
        import torchvision

        if not (self.separable and self.training) or torchvision._is_tracing() or self.sampling_ratio <= 0:
            return super().forward(x, boxes, image_shapes)
        feats = [v for k, v in x.items() if k in self.featmap_names]
        if self.scales is None or self.map_levels is None:
            self._levels_setup(feats, image_shapes)
        rois = torch.cat([torch.cat([torch.full((len(b), 1), float(i), dtype=b.dtype, device=b.device), b], dim=1)
                          for i, b in enumerate(boxes)], dim=0)
        if len(feats) == 1:
            return roi_align_separable(feats[0], rois, self.output_size, self.scales[0], self.sampling_ratio)
        levels = self.map_levels(boxes)
        out = feats[0].new_zeros((rois.shape[0], feats[0].shape[1]) + tuple(self.output_size))
        for lvl, (f, scale) in enumerate(zip(feats, self.scales)):
            idx = torch.nonzero(levels == lvl).flatten()
            if idx.numel():
                out = out.index_copy(0, idx, roi_align_separable(f, rois[idx], self.output_size, scale,
                                                                 self.sampling_ratio))
        return out


def set_separable(model: torch.nn.Module, on: bool) -> int:
    """Switch every `SeparableMultiScaleRoIAlign` in `model` to the separable (True) or torchvision's
    pooling in training mode; returns how many poolers were switched."""
    n = 0
    for m in model.modules():
        if isinstance(m, SeparableMultiScaleRoIAlign):
            m.separable = bool(on)
            n += 1
    return n
