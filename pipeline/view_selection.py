"""Pixelwise view selection of a PatchMatch iteration: which source views score a pixel's
candidates, and with what weight.

Owns the view-selection priors of the learned scorer (`geometric_priors`: triangulation angle,
incidence angle, depth ratio), the per-plane selection (`select_views`: top-k, or Gumbel top-k
with its log-probability for training) and the multi-hypothesis joint selection of the ncc
scorer (`joint_view_selection`, ACMH). Visibilities (S, H, W) sum to 1 over the selected views;
selected (k, H, W) are source indices. Pure tensor functions, no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .context import StageContext
from .geometry import vec_norm

#: width (in units of 1 - NCC) of the soft visibility weights of the ncc scorer's views
NCC_VIEW_SIGMA = 0.6


def geometric_priors(ctx: StageContext, depth: Tensor, normal: Tensor) -> Tensor:
    """View-selection priors (S, H, W, 3) at planes depth (H, W), normal (3, H, W):
    triangulation angle (rad) between the rays from the reference and the source centre to the
    3D point X, incidence angle (rad) between the normal and the direction X -> source centre,
    and log(z_src / d_ref) (depth ratio)."""
    X = depth[None] * ctx.rays  # 3 x H x W
    to_ref = -X / vec_norm(X, 0).clamp_min(1e-12)
    to_src = ctx.src_centres[:, :, None, None] - X[None]
    to_src = to_src / vec_norm(to_src, 1).clamp_min(1e-12)
    tri = torch.acos((to_src * to_ref[None]).sum(1).clamp(-1, 1))
    inc = torch.acos((to_src * normal[None]).sum(1).clamp(-1, 1))
    R = ctx.src_T_ref[:, :3, :3]
    t = ctx.src_T_ref[:, :3, 3]
    z_src = torch.einsum("sj,jhw->shw", R[:, 2], X) + t[:, 2, None, None]
    ratio = torch.log(z_src.clamp_min(1e-6) / depth.clamp_min(1e-6)[None])
    return torch.stack([tri, inc, ratio], dim=-1)


@dataclass
class ViewSelection:
    """visibility (S, H, W) >= 0 summing to 1 over the selected views (0 elsewhere); selected
    (k, H, W) int64 view indices; log_prob (H, W) of the selection under the view policy (only when
    sampled, else None)."""

    visibility: Tensor
    selected: Tensor
    log_prob: Tensor | None = None


def select_views(
    ctx: StageContext,
    pho_current: Tensor,
    corr_current: Tensor | None,
    depth: Tensor,
    normal: Tensor,
    sample: bool = False,
    generator=None,
) -> ViewSelection:
    """Pixelwise view selection (step 1) from the per-view scores of the current plane.

    pho_current: (S, H, W) photometric log-disbelief of the current plane per source.
    ncc: top-k lowest score, soft weights exp(-c^2 / (2 NCC_VIEW_SIGMA^2)) with c = 1 - NCC.
    learned: logits = model.view_logits(corr (S, H, W, G), priors (S, H, W, 3)); top-k (or
    Gumbel top-k sampling when `sample`, with its Plackett-Luce log-probability), weights =
    softmax of the selected logits.
    """
    o = ctx.options
    S = ctx.num_sources
    k = min(o.num_selected_views, S)
    if o.scorer == "ncc":
        c = pho_current * (2.0 / o.score_max)
        logits = -c
        soft = torch.exp(-(c**2) / (2 * NCC_VIEW_SIGMA**2))
    else:
        priors = geometric_priors(ctx, depth, normal)
        logits = ctx.model.view_logits(corr_current.permute(0, 2, 3, 1), priors)
        soft = None
    log_prob = None
    if sample:
        u = torch.rand(logits.shape, generator=generator, device=logits.device, dtype=logits.dtype)
        g = logits.detach() - torch.log(-torch.log(u.clamp(1e-12, 1 - 1e-7)))
        selected = torch.topk(g, k, dim=0).indices
        lp = torch.zeros_like(logits[0])
        remaining = torch.ones_like(logits, dtype=torch.bool)
        for j in range(k):
            masked = torch.where(remaining, logits, torch.full_like(logits, -float("inf")))
            lse = torch.logsumexp(masked, dim=0)
            lp = lp + torch.gather(logits, 0, selected[j : j + 1])[0] - lse
            remaining = remaining.scatter(0, selected[j : j + 1], False)
        log_prob = lp
    else:
        selected = torch.topk(logits.detach(), k, dim=0).indices
    sel_mask = torch.zeros_like(logits, dtype=torch.bool).scatter(0, selected, True)
    if soft is None:
        masked = torch.where(sel_mask, logits, torch.full_like(logits, -float("inf")))
        vis = torch.softmax(masked, dim=0)
    else:
        w = soft * sel_mask
        total = w.sum(0, keepdim=True)
        vis = torch.where(total > 1e-8, w / total.clamp_min(1e-8), sel_mask.float() / k)
    return ViewSelection(visibility=vis, selected=selected, log_prob=log_prob)


#: joint view selection (ACMH): a source matches a hypothesis well when its 1 - NCC is below
#: JOINT_GOOD_COST * exp(-t^2 / JOINT_GOOD_DECAY) at iteration t, badly when above JOINT_BAD_COST;
#: a source is kept when more than JOINT_MIN_GOOD hypotheses match well and fewer than
#: JOINT_MAX_BAD badly; its weight is the mean of exp(-c^2 / (2 JOINT_SIGMA^2)) over the good ones
JOINT_GOOD_COST = 0.8
JOINT_GOOD_DECAY = 90.0
JOINT_BAD_COST = 1.2
JOINT_MIN_GOOD = 2
JOINT_MAX_BAD = 3
JOINT_SIGMA = 0.3
#: weight factor (1 + JOINT_PRIOR) of a source the previous iteration selected
JOINT_PRIOR = 0.5


def joint_view_selection(
    ctx: StageContext, pho_hyp: Tensor, iteration: int, fallback: ViewSelection,
    prev_visibility: Tensor | None = None,
) -> ViewSelection:
    """Multi-hypothesis joint view selection (ACMH) of the ncc scorer.

    pho_hyp (S, M, H, W): photometric log-disbelief of M hypotheses (the current plane and the
    propagated ones) on every source. Sources are kept and weighted per the JOINT_* constants; a
    source with visibility > 0 in prev_visibility (S, H, W) gets its weight times 1 + JOINT_PRIOR.
    The k = num_selected_views heaviest kept sources are selected, their weights normalised;
    pixels where no source is kept use `fallback` (the current-plane selection).
    """
    o = ctx.options
    S = ctx.num_sources
    k = min(o.num_selected_views, S)
    c = pho_hyp * (2.0 / o.score_max)
    good = c < JOINT_GOOD_COST * math.exp(-(iteration**2) / JOINT_GOOD_DECAY)
    n_good = good.sum(dim=1)
    n_bad = (c > JOINT_BAD_COST).sum(dim=1)
    w = (torch.exp(-(c**2) / (2 * JOINT_SIGMA**2)) * good).sum(dim=1) / n_good.clamp_min(1)
    w = torch.where((n_good > JOINT_MIN_GOOD) & (n_bad < JOINT_MAX_BAD), w, torch.zeros_like(w))
    if prev_visibility is not None:
        w = w * (1.0 + JOINT_PRIOR * (prev_visibility > 0).to(w.dtype))
    top = torch.topk(w, k, dim=0)
    sel_mask = torch.zeros_like(w, dtype=torch.bool).scatter(0, top.indices, True) & (w > 0)
    wk = w * sel_mask
    total = wk.sum(0, keepdim=True)
    any_kept = total[0] > 0
    vis = torch.where(any_kept[None], wk / total.clamp_min(1e-12), fallback.visibility)
    selected = torch.where(any_kept[None], top.indices, fallback.selected)
    return ViewSelection(visibility=vis, selected=selected)
