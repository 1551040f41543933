"""Classical multi-view track refinement: normalised cross-correlation (NCC) patch alignment.

Every query view of a track is aligned to the reference view: the reference's `template x template`
grey patch is correlated (zero-mean, unit-variance NCC) with the query at every integer offset of
its `+-radius` window, and the peak is located to sub-pixel accuracy by a parabola through the
peak and its neighbours along each axis. It is the baseline the learned refiner has to beat and a
refiner a user can pick (`refine.refiner=ncc`).

It has the `MultiViewRefiner` interface that refinement and the track benchmark use (`p`, `w`,
`features`, `forward`, `match` -> `RefinerOutput`), so it runs through the same batching, track
segments and image turns. Its "patches" are `p = template + 2 * radius` wide grey windows around
each location; there is no reference search (`w = 1`: the reference stays where it is). The
returned variance is a confidence measure, not a heatmap variance: `(1 - peak NCC)` in px^2 units
of a unit-variance peak, larger for worse matches.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .refiner import RefinerOutput, extract_patches

_GREY = (0.299, 0.587, 0.114)


class NCCRefiner(nn.Module):
    """NCC of the reference's `template`-pixel patch over each query's `+-radius` window."""

    def __init__(self, template: int = 15, radius: int = 7, eps: float = 1e-4):
        super().__init__()
        if template % 2 == 0 or template < 3 or radius < 1:
            raise ValueError(f"ncc template={template} must be odd and >= 3, radius={radius} >= 1")
        self.template, self.radius, self.eps = template, radius, eps
        self.p = template + 2 * radius
        self.w = 1  # no reference-location search
        self.transformer = None  # for the ablation switches that turn the transformer off

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, 1, H, W) grey."""
        weights = images.new_tensor(_GREY).view(1, 3, 1, 1)
        return (images * weights).sum(1, keepdim=True)

    token_features = features  # no per-pixel token map: `match(..., tokens=True)` is the same

    def forward(self, features: torch.Tensor, image_index: torch.Tensor, locations: torch.Tensor,
                valid: torch.Tensor) -> RefinerOutput:
        return self.match(extract_patches(features, image_index, locations, self.p), locations, valid)

    def scores(self, ref: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
        """NCC maps: `ref (N, p, p)`, `query (N, p, p)` -> `(N, 2r+1, 2r+1)`, entry [dy, dx] the score
        of the reference template displaced by (dx - r, dy - r) in the query."""
        t, r = self.template, self.radius
        tmpl = ref[:, r:r + t, r:r + t]
        tmpl = tmpl - tmpl.mean(dim=(1, 2), keepdim=True)
        tnorm = tmpl.pow(2).sum(dim=(1, 2)).sqrt()  # (N,)
        n = len(ref)
        # correlation of each query with its own template: a grouped convolution
        corr = F.conv2d(query[None], tmpl[:, None], groups=n)[0]  # (N, 2r+1, 2r+1)
        q = query[:, None]
        mean = F.avg_pool2d(q, t, stride=1)[:, 0]
        sq = F.avg_pool2d(q * q, t, stride=1)[:, 0]
        qvar = (sq - mean * mean).clamp_min(0) * (t * t)  # sum of squared deviations per window
        # corr uses the zero-mean template, so the window mean drops out of the numerator
        return corr / (tnorm[:, None, None] * qvar.sqrt() + self.eps)

    def match(self, patches: torch.Tensor, locations: torch.Tensor, valid: torch.Tensor,
              tokens: bool = False) -> RefinerOutput:
        """`patches (T, V, p, p, 1)` grey windows, view 0 the reference (`tokens` is ignored)."""
        T, V = valid.shape
        r, p = self.radius, self.p
        grey = patches[..., 0]
        Q = V - 1
        ref = grey[:, :1].expand(T, Q, p, p).reshape(-1, p, p)
        score = self.scores(ref, grey[:, 1:].reshape(-1, p, p))  # (T*Q, s, s)
        s = 2 * r + 1
        flat = score.reshape(len(score), -1)
        peak, idx = flat.max(dim=1)
        py, px = idx // s, idx % s
        offset = torch.stack([_parabola(score, py, px, axis=1), _parabola(score, py, px, axis=0)], -1)
        offset = offset + torch.stack([px, py], -1).to(offset.dtype) - r  # (T*Q, 2)
        mean = offset.reshape(T, Q, 2).to(locations.dtype)
        var = (1.0 - peak).clamp_min(1e-6).reshape(T, Q).to(locations.dtype)
        qvalid = valid[:, 1:]
        mean = mean * qvalid[..., None]
        var = var * qvalid
        loc = torch.cat([locations[:, :1], locations[:, 1:] + mean], dim=1)
        v = torch.cat([var.new_zeros(T, 1), var], dim=1)
        heat = torch.zeros(T, V, s, s, dtype=locations.dtype, device=locations.device)
        heat[:, 1:] = score.reshape(T, Q, s, s).to(locations.dtype) * qvalid[..., None, None]
        zero = torch.zeros(1, 2, dtype=locations.dtype, device=locations.device)
        return RefinerOutput(loc, v, loc, v, heat, zero, mean[:, None], var[:, None], var[:, None])


def _parabola(score: torch.Tensor, py: torch.Tensor, px: torch.Tensor, axis: int) -> torch.Tensor:
    """Sub-pixel offset of the peak along `axis` (1: x, 0: y) from a parabola through the peak and
    its two neighbours; 0 at the border of the map or for a flat/degenerate fit; within +-0.5."""
    n, s, _ = score.shape
    rows = torch.arange(n, device=score.device)
    c = py if axis == 0 else px
    inner = (c > 0) & (c < s - 1)
    lo, hi = (c - 1).clamp(0, s - 1), (c + 1).clamp(0, s - 1)
    if axis == 0:
        a, b, d = score[rows, lo, px], score[rows, py, px], score[rows, hi, px]
    else:
        a, b, d = score[rows, py, lo], score[rows, py, px], score[rows, py, hi]
    denom = a - 2 * b + d
    off = torch.where(inner & (denom < -1e-9), 0.5 * (a - d) / denom.clamp(max=-1e-9), torch.zeros_like(b))
    return off.clamp(-0.5, 0.5)


__all__ = ["NCCRefiner"]
