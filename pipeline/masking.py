"""Masked PatchMatch stages: masked pixels get no depth and cost nothing outside their bounding
box. This module sits above the engine: it imports `pipeline.patchmatch`, the engine never
imports it.

Owns `run_stage_masked` (crops the reference view to the bounding box of its unmasked pixels,
runs `pipeline.patchmatch.run_stage` on the crop and pastes the result into full-size maps with
depth 0 at every masked pixel, so the stage's time follows the box's area), its geometry
(`mask_box`, `crop_view`, `computed_pixels`) and `stage_mask` (a working-size mask at a stage's
resolution). What a mask changes inside the engine (masked reference pixels never support a
match, masked source pixels never support a candidate) is `pipeline.source_masks`. Pure tensor
functions, no I/O.
"""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .options import PatchMatchOptions
from .patchmatch import run_stage
from .types import StageMaps, StageProblem, ViewTensors

__all__ = ["stage_mask", "mask_box", "computed_pixels", "crop_view", "run_stage_masked", "CROP_MARGIN_PX"]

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
