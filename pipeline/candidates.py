"""Candidate planes of one PatchMatch iteration: propagation and perturbation.

Owns `propose_candidates` (the current plane, the propagated neighbour planes re-intersected
with each pixel's ray, the random perturbations, the planar prior's plane) and the adaptive
checkerboard neighbour choice (`checkerboard_index`); which candidates and how many is
`pipeline.search_space`. Candidates are stacked along a leading N axis, index 0 the current
plane: depths (N, H, W), normals (N, 3, H, W) in the reference frame. Pure tensor functions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .context import StageContext
from .geometry import perturb_normals, propagate_plane_depth, random_normals
from .plane_init import random_depths
from .search_space import CHECKERBOARD_REGIONS, LOCAL_REGIONS, is_local_stage


def first_argmin(x: Tensor) -> Tensor:
    """argmin over dim 0 (first minimum on ties) via torch.min, which on CPU is ~10x faster
    than torch.argmin over a leading dimension (measured on (17, 180, 270) float32)."""
    return torch.min(x, dim=0).indices


def checkerboard_index(ctx: StageContext, cost: Tensor, regions: tuple[int, ...] | None = None) -> Tensor:
    """Adaptive checkerboard sampling: (R, H*W) int64 flat pixel index of the neighbour with the
    lowest `cost` (H, W) (the current planes' aggregated cost at their own pixels) in each of the
    R CHECKERBOARD_REGIONS named by `regions` (default all 8) around every pixel (offsets outside
    the image never win; a region wholly outside falls back to the border-clamped first offset)."""
    H, W = ctx.H, ctx.W
    chosen = [CHECKERBOARD_REGIONS[i] for i in (range(len(CHECKERBOARD_REGIONS)) if regions is None else regions)]
    pad = max(max(abs(dx), abs(dy)) for reg in chosen for dx, dy in reg)
    c = torch.nan_to_num(cost.detach().float(), nan=float("inf"))
    cp = F.pad(c[None, None], (pad, pad, pad, pad), value=float("inf"))[0, 0]
    dev = cost.device
    v = torch.arange(H, device=dev)[:, None]
    u = torch.arange(W, device=dev)[None, :]
    out = []
    for reg in chosen:
        stack = torch.stack([cp[pad + dy : pad + dy + H, pad + dx : pad + dx + W] for dx, dy in reg])
        j = first_argmin(stack)
        off = torch.tensor(reg, device=dev, dtype=torch.int64)
        vv = (v + off[:, 1][j]).clamp(0, H - 1)
        uu = (u + off[:, 0][j]).clamp(0, W - 1)
        out.append((vv * W + uu).reshape(-1))
    return torch.stack(out)


def propose_candidates(
    ctx: StageContext, depth: Tensor, normal: Tensor, iteration: int, generator=None,
    cost: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Candidate planes (N, H, W), (N, 3, H, W) for every pixel (N = num_candidates(options,
    ctx.stage)).

    Order: current plane; the propagated neighbour planes re-intersected with this pixel's ray
    (propagation 'fixed': the 12 neighbours at PROPAGATION_OFFSETS; 'checkerboard': the
    lowest-`cost` neighbour of each of the 8 CHECKERBOARD_REGIONS, cost (H, W) required); then
    (perturbed depth, current normal), (current depth, perturbed normal), (both perturbed),
    (random depth, random normal), and with refinement 'separate' also (random depth, current
    normal), (current depth, random normal); last, where the context has a planar prior, the
    prior plane (the current plane at pixels without one). A 'local' last stage
    (last_stage_search) keeps only the LOCAL_PROPAGATION / LOCAL_REGIONS neighbours and the first
    three perturbations (no random planes). Perturbations: inverse depth by
    U(-a, a) * (1/d_min - 1/d_max), a = depth_perturbation * decay^iteration; normals rotated by
    up to normal_perturbation_deg * decay^iteration. Depths clamped to the depth range.
    """
    o = ctx.options
    rays = ctx.rays
    local = is_local_stage(o, ctx.stage)
    if o.propagation == "checkerboard":
        if cost is None:
            raise ValueError("propagation 'checkerboard' needs the current planes' cost")
        index = checkerboard_index(ctx, cost, LOCAL_REGIONS if local else None)
        rays_nb = rays.reshape(3, -1)[:, index].reshape(3, index.shape[0], ctx.H, ctx.W).transpose(0, 1)
    else:
        index, rays_nb = ctx.propagation_tables()
    P = index.shape[0]
    d_nb = depth.reshape(-1)[index].reshape(P, ctx.H, ctx.W)
    n_nb = normal.reshape(3, -1)[:, index].reshape(3, P, ctx.H, ctx.W).transpose(0, 1)
    ds = [depth[None], propagate_plane_depth(d_nb, n_nb, rays_nb, rays)]
    ns = [normal[None], n_nb]
    f = o.perturbation_decay**iteration * o.perturbation_stage_decay**ctx.stage
    dmin, dmax = ctx.depth_range
    span = 1.0 / dmin - 1.0 / dmax
    dev = depth.device
    u = torch.rand((2, ctx.H, ctx.W), generator=generator, device=dev) * 2 - 1
    inv = (1.0 / depth)[None] + u * (o.depth_perturbation * f * span)
    inv = inv.clamp(1.0 / dmax, 1.0 / dmin)
    d_pert = 1.0 / inv
    n_pert = perturb_normals(normal[None].expand(2, -1, -1, -1), rays, o.normal_perturbation_deg * f, generator)
    if local:
        ds.append(torch.stack([d_pert[0], depth, d_pert[1]]))
        ns.append(torch.stack([normal, n_pert[0], n_pert[1]]))
    else:
        d_rand = random_depths((1, ctx.H, ctx.W), ctx.depth_range, generator, dev)[0]
        n_rand = random_normals(1, rays, generator=generator, max_angle_deg=60.0)[0]
        ds.append(torch.stack([d_pert[0], depth, d_pert[1], d_rand]))
        ns.append(torch.stack([normal, n_pert[0], n_pert[1], n_rand]))
    if o.refinement == "separate" and not local:
        d_rand2 = random_depths((1, ctx.H, ctx.W), ctx.depth_range, generator, dev)[0]
        n_rand2 = random_normals(1, rays, generator=generator, max_angle_deg=60.0)[0]
        ds.append(torch.stack([d_rand2, depth]))
        ns.append(torch.stack([normal, n_rand2]))
    if ctx.prior is not None:
        d_p, n_p, mask = ctx.prior
        ds.append(torch.where(mask, d_p, depth)[None])
        ns.append(torch.where(mask[None], n_p, normal)[None])
    cd = torch.cat(ds).clamp(dmin, dmax)
    cn = torch.cat(ns)
    return cd, cn
