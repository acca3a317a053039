"""Pixel masks in PatchMatch: masked pixels get no depth, cost nothing outside their bounding box,
and never support a match.

Owns `run_stage_masked` (crops the reference view to the bounding box of its unmasked pixels,
runs `pipeline.patchmatch.run_stage` on the crop and pastes the result into full-size maps with
depth 0 at every masked pixel, so the stage's time follows the box's area), the helpers the
engine calls when views carry a mask (`masked_support`: supporting pixels that fall on masked
reference pixels get weight 0; `mask_source_scores`: a candidate whose centre projects onto a
masked source pixel gets the worst photometric score there, so that source never supports it),
and `stage_mask` (a working-size mask at a stage's resolution). Pure tensor functions, no I/O.
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .options import PatchMatchOptions
from .types import StageMaps, StageProblem, ViewTensors

__all__ = ["stage_mask", "mask_box", "computed_pixels", "crop_view", "run_stage_masked", "masked_support", "mask_source_scores",
           "CROP_MARGIN_PX"]

#: context kept around the unmasked pixels' bounding box (propagation reaches 5 px, the 5x5
#: ncc window 4 px): pixels in the margin are computed but written as masked.
CROP_MARGIN_PX = 6


def stage_mask(mask_work: np.ndarray, hw: tuple[int, int], device="cpu") -> Tensor:
    """(h, w) bool tensor of a working-size mask (H, W) bool (True = reconstruct) at a stage
    size: a stage pixel is kept when at least half of the working pixels it covers are."""
    m = np.asarray(mask_work).astype(np.float32)
    h, w = int(hw[0]), int(hw[1])
    if m.shape != (h, w):
        interp = cv2.INTER_AREA if h < m.shape[0] else cv2.INTER_NEAREST
        m = cv2.resize(m, (w, h), interpolation=interp)
    return torch.from_numpy(np.ascontiguousarray(m >= 0.5)).to(device)


def mask_box(mask: Tensor, margin: int = CROP_MARGIN_PX) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) of the unmasked pixels of mask (h, w) bool, grown by margin and clipped;
    None when nothing is unmasked."""
    rows = torch.nonzero(mask.any(dim=1)).flatten()
    cols = torch.nonzero(mask.any(dim=0)).flatten()
    if len(rows) == 0:
        return None
    h, w = mask.shape
    return (max(0, int(rows[0]) - margin), min(h, int(rows[-1]) + 1 + margin),
            max(0, int(cols[0]) - margin), min(w, int(cols[-1]) + 1 + margin))


def computed_pixels(mask: Tensor | None, hw: tuple[int, int]) -> int:
    """Pixels `run_stage_masked` reconstructs for a reference mask (the crop's area)."""
    if mask is None or bool(mask.all()):
        return int(hw[0]) * int(hw[1])
    box = mask_box(mask.bool())
    return 0 if box is None else (box[1] - box[0]) * (box[3] - box[2])


def crop_view(view: ViewTensors, box: tuple[int, int, int, int]) -> ViewTensors:
    """The view restricted to rows r0:r1, columns c0:c1 (K's principal point shifted)."""
    r0, r1, c0, c1 = box
    K = view.K.clone()
    K[0, 2] -= c0
    K[1, 2] -= r0

    def cut(x):
        return None if x is None else x[..., r0:r1, c0:c1].contiguous()

    return replace(view, image=cut(view.image), K=K, features=cut(view.features),
                   coplanarity=cut(view.coplanarity), mask=cut(view.mask))


def _crop_prev(prev: StageMaps, hw: tuple[int, int], box) -> StageMaps:
    """Previous-stage maps nearest-upsampled to the full stage size (h, w), then cropped (so
    the engine's own upsampling of the crop is the identity; with `upsampling: bilateral` a
    masked view is therefore upsampled by nearest neighbour)."""
    r0, r1, c0, c1 = box

    def up(x, dims):
        x = x.float()
        x = x[None, None] if dims == 2 else x[None]
        x = F.interpolate(x, size=hw, mode="nearest")
        x = x[0, 0] if dims == 2 else x[0]
        return x[..., r0:r1, c0:c1].contiguous()

    return StageMaps(depth=up(prev.depth, 2), normal=up(prev.normal, 3),
                     visibility=up(prev.visibility, 3), score=up(prev.score, 2))


def _empty_maps(hw, num_sources: int, score: float, device) -> StageMaps:
    h, w = hw
    normal = torch.zeros((3, h, w), device=device)
    normal[2] = -1.0
    return StageMaps(depth=torch.zeros((h, w), device=device), normal=normal,
                     visibility=torch.zeros((num_sources, h, w), device=device),
                     score=torch.full((h, w), float(score), device=device))


def run_stage_masked(options: PatchMatchOptions, problem: StageProblem, model=None,
                     generator: torch.Generator | None = None) -> StageMaps:
    """`run_stage` for a reference view whose `mask` (h, w) bool may exclude pixels.

    Without a mask (or with nothing masked) this is `run_stage`. Otherwise only the bounding box
    of the unmasked pixels (plus CROP_MARGIN_PX) is reconstructed; the returned maps have the
    full stage size with depth 0, normal (0, 0, -1), visibility 0 and score S_max at every masked
    pixel. A view with no unmasked pixel costs nothing.
    """
    from .patchmatch import run_stage  # noqa: PLC0415 - patchmatch imports this module

    ref = problem.ref
    mask = ref.mask
    if mask is None or bool(mask.all()):
        return run_stage(options, problem, model=model, generator=generator)
    hw = ref.hw
    dev = ref.image.device
    mask = mask.to(dev).bool()
    box = mask_box(mask)
    out = _empty_maps(hw, len(problem.sources), options.score_max, dev)
    if box is None:
        return out
    r0, r1, c0, c1 = box
    sub = replace(
        problem,
        ref=crop_view(ref, box),
        prev_ref=None if problem.prev_ref is None else _crop_prev(problem.prev_ref, hw, box),
        extra={**problem.extra, "crop": box},
    )
    maps = run_stage(options, sub, model=model, generator=generator)
    keep = mask[r0:r1, c0:c1]
    out.depth[r0:r1, c0:c1] = torch.where(keep, maps.depth, out.depth[r0:r1, c0:c1])
    out.normal[:, r0:r1, c0:c1] = torch.where(keep[None], maps.normal, out.normal[:, r0:r1, c0:c1])
    out.visibility[:, r0:r1, c0:c1] = torch.where(keep[None], maps.visibility, out.visibility[:, r0:r1, c0:c1])
    out.score[r0:r1, c0:c1] = torch.where(keep, maps.score, out.score[r0:r1, c0:c1])
    return out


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


def _mask_projection(ctx) -> tuple[Tensor, Tensor]:
    """(A (S, 3, H, W), t (S, 3)): a reference pixel at depth d projects to d * A + t in source
    s (homogeneous pixel coordinates), A = K_s R_s rays, t = K_s t_s. Built once per stage."""
    cached = getattr(ctx, "_mask_proj", None)
    if cached is None:
        KR = ctx.K_src @ ctx.src_T_ref[:, :3, :3]  # S x 3 x 3
        A = torch.einsum("sij,jhw->sihw", KR, ctx.rays).contiguous()
        t = (ctx.K_src @ ctx.src_T_ref[:, :3, 3:])[..., 0]  # S x 3
        cached = (A, t)
        ctx._mask_proj = cached
    return cached


def mask_source_scores(ctx, score: Tensor, depth: Tensor, selected: Tensor | None = None) -> Tensor:
    """score (S or k, N, H, W) with S_max wherever candidate depth (N, H, W)'s pixel centre
    projects onto a masked pixel of that source (ctx.src_mask (S, Hs, Ws) bool, True = valid);
    per-pixel sources `selected` (k, H, W) when the scores are of the selected views only.
    Unchanged without source masks. Projections outside a source image are left alone."""
    src_mask = getattr(ctx, "src_mask", None)
    if src_mask is None:
        return score
    smax = float(ctx.options.score_max)
    A, t = _mask_projection(ctx)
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
