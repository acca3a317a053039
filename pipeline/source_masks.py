"""Source and reference pixel masks inside the PatchMatch engine: what a mask changes about
scoring (the masked stage itself, cropping and pasting, is `pipeline.masking`, above the engine).

Owns `masked_support` (supporting pixels that fall on masked reference pixels get weight 0),
`mask_projection` (how a reference pixel at depth d lands in each source, built once per stage
into the StageContext) and `mask_source_scores` (a candidate whose centre projects onto a masked
source pixel gets the worst photometric score there, so that source never supports it). Masks
are bool, True = valid (may be reconstructed / may support a match). Pure tensor functions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["masked_support", "mask_projection", "mask_source_scores"]


def masked_support(support: Tensor, mask: Tensor | None, offsets: Tensor) -> Tensor:
    """Support weights (Q, H, W) with weight 0 where the supporting pixel p + o_q is masked in the
    reference mask (H, W) bool (True = valid) while p itself is not (masked pixels keep their
    weights: their result is discarded, and all-zero weights would leave them undefined)."""
    if mask is None or bool(mask.all()):
        return support
    H, W = mask.shape
    m = mask.to(support.device).bool()
    pad = int(offsets.abs().max())
    mp = F.pad(m[None, None].float(), (pad, pad, pad, pad), value=1.0)[0, 0].bool()
    out = support.clone()
    for q, (dx, dy) in enumerate(offsets.tolist()):
        shifted = mp[pad + dy:pad + dy + H, pad + dx:pad + dx + W]
        out[q] = torch.where(m & ~shifted, torch.zeros_like(out[q]), out[q])
    return out


def mask_projection(K_src: Tensor, src_T_ref: Tensor, rays: Tensor) -> tuple[Tensor, Tensor]:
    """(A (S, 3, H, W), t (S, 3)): a reference pixel at depth d projects to d * A + t in source
    s (homogeneous pixel coordinates), A = K_s R_s rays, t = K_s t_s; K_src (S, 3, 3), src_T_ref
    (S, 4, 4), rays (3, H, W) = K_ref^-1 [u, v, 1]. `build_context` builds it once per stage."""
    KR = K_src @ src_T_ref[:, :3, :3]  # S x 3 x 3
    A = torch.einsum("sij,jhw->sihw", KR, rays).contiguous()
    t = (K_src @ src_T_ref[:, :3, 3:])[..., 0]  # S x 3
    return A, t


def mask_source_scores(score: Tensor, depth: Tensor, src_mask: Tensor | None,
                       projection: tuple[Tensor, Tensor] | None, score_max: float,
                       selected: Tensor | None = None) -> Tensor:
    """score (S or k, N, H, W) with score_max wherever candidate depth (N, H, W)'s pixel centre
    projects onto a masked pixel of that source (src_mask (S, Hs, Ws) bool, True = valid;
    projection: its `mask_projection`); per-pixel sources `selected` (k, H, W) when the scores
    are of the selected views only. Unchanged without source masks (src_mask None).
    Projections outside a source image are left alone."""
    if src_mask is None:
        return score
    smax = float(score_max)
    A, t = projection
    S, Hs, Ws = src_mask.shape
    flat = src_mask.reshape(S, -1)
    out = score.clone()
    for i in range(score.shape[0]):
        if selected is None:
            Ai, ti = A[i], t[i][:, None, None]  # 3 x H x W, 3 x 1 x 1
        else:
            s_idx = selected[i]  # H x W
            Ai = A.gather(0, s_idx[None, None].expand(1, 3, -1, -1))[0]  # 3 x H x W (per-pixel source)
            ti = t[s_idx].permute(2, 0, 1)  # 3 x H x W
        x = depth[:, None] * Ai[None] + ti[None]  # N x 3 x H x W
        z = x[:, 2]
        zs = torch.where(z > 1e-9, z, torch.ones_like(z))
        u = torch.round(x[:, 0] / zs).long()
        v = torch.round(x[:, 1] / zs).long()
        inside = (z > 1e-9) & (u >= 0) & (u < Ws) & (v >= 0) & (v < Hs)
        lin = v.clamp_(0, Hs - 1).mul_(Ws).add_(u.clamp_(0, Ws - 1))
        valid = flat[i][lin] if selected is None else flat[s_idx[None].expand_as(lin), lin]
        out[i].masked_fill_(inside & ~valid, smax)
    return out
