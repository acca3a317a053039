"""Initial planes of a PatchMatch stage: random planes (stage 0, and re-drawn invalid pixels)
and the previous stage's planes upsampled to this stage's grid (nearest or joint bilateral).

A plane per reference pixel is (depth d (H, W), unit normal n (3, H, W) in the reference frame,
facing the camera); depths are drawn uniform in inverse depth over the stage's depth range.
Pure tensor functions, no I/O.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .context import StageContext
from .geometry import face_camera, propagate_plane_depth, random_normals, vec_norm
from .types import StageMaps


def random_depths(shape, depth_range, generator=None, device=None) -> Tensor:
    """Depths uniform in inverse depth over depth_range (min, max); shape e.g. (N, H, W)."""
    dmin, dmax = depth_range
    u = torch.rand(shape, generator=generator, device=device)
    inv = 1.0 / dmax + u * (1.0 / dmin - 1.0 / dmax)
    return 1.0 / inv


def init_planes(ctx: StageContext, generator=None) -> tuple[Tensor, Tensor]:
    """Random planes: depth (H, W) uniform in inverse depth, normal (3, H, W) facing the camera."""
    d = random_depths((1, ctx.H, ctx.W), ctx.depth_range, generator, ctx.rays.device)[0]
    n = random_normals(1, ctx.rays, generator=generator, max_angle_deg=60.0)[0]
    return d, n


#: upsampling 'bilateral': spatial sigma (coarse pixels) and intensity sigma (in [0, 1]) of the
#: joint bilateral weight that picks one of the 3x3 coarse planes
UPSAMPLE_SIGMA_SPATIAL = 1.0
UPSAMPLE_SIGMA_COLOR = 0.08


def bilateral_upsample_planes(depth: Tensor, normal: Tensor, ctx: StageContext) -> tuple[Tensor, Tensor]:
    """Joint bilateral plane upsampling of coarse planes depth (h, w), normal (3, h, w) to the
    context's (H, W): every pixel p takes, of the 3x3 coarse pixels q around its position in the
    coarse grid, the plane maximising exp(-|p - q|^2 / (2 s_s^2) - (I(p) - I_c(q))^2 / (2 s_c^2))
    (positions in coarse pixels, I the reference intensity, I_c its area average at (h, w)),
    and intersects that plane with p's ray (UPSAMPLE_SIGMA_*)."""
    h, w = depth.shape
    H, W = ctx.H, ctx.W
    dev = depth.device
    # the ncc scorer's reference is the intensity; the learned one's features have no such
    # guide, so it selects by position alone
    gray = ctx.ref[0] if ctx.options.scorer == "ncc" else None
    uc = (torch.arange(W, device=dev, dtype=torch.float32) + 0.5) * (w / W) - 0.5
    vc = (torch.arange(H, device=dev, dtype=torch.float32) + 0.5) * (h / H) - 0.5
    i0 = uc.round().long().clamp(0, w - 1)
    j0 = vc.round().long().clamp(0, h - 1)
    if gray is not None:
        coarse = F.interpolate(gray[None, None], size=(h, w), mode="area")[0, 0]
    best_w = None
    best_idx = None
    for dj in (-1, 0, 1):
        jj = (j0 + dj).clamp(0, h - 1)
        for di in (-1, 0, 1):
            ii = (i0 + di).clamp(0, w - 1)
            ds2 = (vc - jj.float())[:, None] ** 2 + (uc - ii.float())[None, :] ** 2
            logw = -ds2 / (2 * UPSAMPLE_SIGMA_SPATIAL**2)
            if gray is not None:
                dc = gray - coarse[jj][:, ii]
                logw = logw - dc * dc / (2 * UPSAMPLE_SIGMA_COLOR**2)
            idx = jj[:, None] * w + ii[None, :]
            if best_w is None:
                best_w, best_idx = logw, idx
            else:
                better = logw > best_w
                best_w = torch.where(better, logw, best_w)
                best_idx = torch.where(better, idx, best_idx)
    flat = best_idx.reshape(-1)
    d_q = depth.reshape(-1)[flat].reshape(H, W)
    n_q = normal.reshape(3, -1)[:, flat].reshape(3, H, W)
    # the chosen coarse pixel's centre in this stage's pixel grid, and its ray
    qi = (flat % w).float().reshape(H, W)
    qj = (flat // w).float().reshape(H, W)
    uq = (qi + 0.5) * (W / w) - 0.5
    vq = (qj + 0.5) * (H / h) - 0.5
    Kinv = torch.linalg.inv(ctx.K_ref)
    rays_q = torch.einsum("ij,jhw->ihw", Kinv, torch.stack([uq, vq, torch.ones_like(uq)]))
    d = propagate_plane_depth(d_q, n_q, rays_q, ctx.rays)
    return torch.where(d_q > 0, d, d_q), n_q


def upsample_planes(prev: StageMaps, ctx: StageContext, generator=None) -> tuple[Tensor, Tensor]:
    """Upsampling of a previous stage's maps to (H, W) (options.upsampling: nearest, or
    `bilateral_upsample_planes`); invalid depths are re-drawn."""
    d = prev.depth.to(ctx.rays.device).float()
    n = prev.normal.to(ctx.rays.device).float()
    if ctx.options.upsampling == "bilateral" and tuple(d.shape) != (ctx.H, ctx.W):
        d, n = bilateral_upsample_planes(d, n, ctx)
    else:
        d = F.interpolate(d[None, None], size=(ctx.H, ctx.W), mode="nearest")[0, 0]
        n = F.interpolate(n[None], size=(ctx.H, ctx.W), mode="nearest")[0]
    dr, nr = init_planes(ctx, generator)
    bad = ~(d > 0) | ~torch.isfinite(d)
    d = torch.where(bad, dr, d).clamp(*ctx.depth_range)
    n = torch.where(bad[None], nr, n)
    n = n / vec_norm(n, 0).clamp_min(1e-12)
    return d, face_camera(n, ctx.rays)
