"""Planar prior of a PatchMatch stage (ACMP): planes from a Delaunay triangulation of the
previous stage's confident pixels, proposed as a candidate and scored by a bounded penalty.

Owns `planar_prior` (the prior's depth (H, W), normal (3, H, W) in the reference frame and
mask (H, W) of one stage, from the previous stage's maps) and `prior_penalty` (the term added
to candidate scores, in units of the photometric score). Pure tensor functions (scipy's Qhull
for the triangulation), no I/O.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .context import StageContext
from .geometry import vec_norm
from .types import StageMaps

#: planar prior: previous-stage pixels are vertices when their score is below this fraction of
#: S_max (ncc: 1 - NCC < 0.3), at most one (the lowest score) per PRIOR_CELL_PX square cell
PRIOR_CONFIDENT_FRACTION = 0.15
PRIOR_CELL_PX = 4
#: triangles seen more obliquely than this (normal against the viewing ray) give no prior
PRIOR_MAX_OBLIQUITY_DEG = 80.0
#: width of the prior penalty 1 - exp(-(dd^2 + da^2) / 2): relative depth and normal angle
PRIOR_SIGMA_REL_DEPTH = 0.02
PRIOR_SIGMA_NORMAL_DEG = 10.0


def planar_prior(ctx: StageContext, prev: StageMaps) -> tuple[Tensor, Tensor, Tensor] | None:
    """Planar prior of one stage from the previous stage's maps `prev` (ACMP).

    Vertices: per PRIOR_CELL_PX cell of prev's grid, the valid pixel of lowest score if below
    PRIOR_CONFIDENT_FRACTION * S_max, back-projected with its depth. Their positions in this
    stage's grid are Delaunay-triangulated; each triangle's plane (through its 3 points, facing
    the camera, dropped when more oblique than PRIOR_MAX_OBLIQUITY_DEG) is intersected with the
    rays of the pixels it covers. Returns (depth (H, W), normal (3, H, W), mask (H, W) bool of
    pixels with a prior inside the depth range) or None (fewer than 3 vertices).
    """
    from scipy.spatial import Delaunay, QhullError  # noqa: PLC0415

    dev = ctx.rays.device
    d = prev.depth.to(dev).float()
    sc = prev.score.to(dev).float()
    h, w = d.shape
    H, W = ctx.H, ctx.W
    c = PRIOR_CELL_PX
    ok = (d > 0) & torch.isfinite(d) & torch.isfinite(sc)
    cost = torch.where(ok, sc, torch.full_like(sc, float("inf")))
    hc, wc = -(-h // c), -(-w // c)
    cost = F.pad(cost, (0, wc * c - w, 0, hc * c - h), value=float("inf"))
    blocks = cost.reshape(hc, c, wc, c).permute(0, 2, 1, 3).reshape(hc, wc, c * c)
    best, arg = blocks.min(dim=-1)
    keep = best < PRIOR_CONFIDENT_FRACTION * ctx.options.score_max
    if int(keep.sum()) < 3:
        return None
    ys = (torch.arange(hc, device=dev)[:, None] * c + arg // c)[keep]
    xs = (torch.arange(wc, device=dev)[None, :] * c + arg % c)[keep]
    dv = d[ys, xs]
    # vertex positions in this stage's pixel grid, their rays and 3D points
    uf = (xs.float() + 0.5) * (W / w) - 0.5
    vf = (ys.float() + 0.5) * (H / h) - 0.5
    Kinv = torch.linalg.inv(ctx.K_ref)
    X = dv[:, None] * (torch.stack([uf, vf, torch.ones_like(uf)], dim=1) @ Kinv.T)  # M x 3
    pts = torch.stack([uf, vf], dim=1).cpu().double().numpy()
    try:
        tri = Delaunay(pts)
    except (QhullError, ValueError):
        return None
    simp = torch.as_tensor(tri.simplices, dtype=torch.int64, device=dev)  # T x 3
    X0, X1, X2 = X[simp[:, 0]], X[simp[:, 1]], X[simp[:, 2]]
    n = torch.linalg.cross(X1 - X0, X2 - X0, dim=1)
    n = n / vec_norm(n, 1).clamp_min(1e-12)
    cen = (X0 + X1 + X2) / 3
    view = cen / vec_norm(cen, 1).clamp_min(1e-12)
    cos = (n * view).sum(1)
    n = torch.where(cos[:, None] > 0, -n, n)
    tri_ok = cos.abs() > math.cos(math.radians(PRIOR_MAX_OBLIQUITY_DEG))
    gv, gu = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    tid = torch.as_tensor(tri.find_simplex(torch.stack([gu.reshape(-1), gv.reshape(-1)], 1).numpy()),
                          dtype=torch.int64, device=dev).reshape(H, W)
    inside = tid >= 0
    t = tid.clamp_min(0)
    n_p = n[t].permute(2, 0, 1)  # 3 x H x W
    off = (n * X0).sum(1)[t]  # n . X for the plane's points
    den = (n_p * ctx.rays).sum(0)
    d_p = off / torch.where(den < -1e-6, den, -torch.ones_like(den))
    dmin, dmax = ctx.depth_range
    mask = inside & tri_ok[t] & (den < -1e-6) & (d_p >= dmin) & (d_p <= dmax)
    d_p = torch.where(mask, d_p, torch.zeros_like(d_p))
    return d_p.contiguous(), n_p.contiguous(), mask


def prior_penalty(ctx: StageContext, depth: Tensor, normal: Tensor) -> Tensor:
    """Bounded planar-prior penalty (N, H, W) of candidates depth (N, H, W), normal (N, 3, H, W):
    weight * (1 - exp(-(dd^2 + da^2) / 2)) with dd the depth difference relative to the prior
    depth over PRIOR_SIGMA_REL_DEPTH and da the normal angle over PRIOR_SIGMA_NORMAL_DEG; 0 where
    the pixel has no prior. weight: planar_prior_weight, scaled by S_max / 2 for ncc."""
    d_p, n_p, mask = ctx.prior
    o = ctx.options
    wgt = o.planar_prior_weight * (o.score_max / 2.0 if o.scorer == "ncc" else 1.0)
    dd = (depth - d_p[None]) / (PRIOR_SIGMA_REL_DEPTH * d_p.clamp_min(1e-6))[None]
    ang = torch.acos((normal * n_p[None]).sum(1).clamp(-1.0, 1.0))
    da = ang / math.radians(PRIOR_SIGMA_NORMAL_DEG)
    pen = wgt * (1.0 - torch.exp(-0.5 * (dd * dd + da * da)))
    return pen * mask[None]
