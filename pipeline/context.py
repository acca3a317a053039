"""What one PatchMatch stage of one reference view works from: the views at the stage's
scale (`make_view_tensors`) and the per-stage constants (`StageContext`, made by `build_context`).

A StageContext holds everything constant over a stage's iterations: reference rays, intrinsics
and relative poses, the depth range, support offsets and weights, the reference and source
features (learned) or intensities (ncc), the previous-stage source depth maps of geometric
consistency, the stage's scorers, the source masks and their projection (built here, so the
engine only reads them), and, set by the stage driver, the planar prior. Frames: the reference
camera frame (x right, y down, z forward); pixel centres at integer coordinates ((0, 0) centre
convention). Pure tensor functions, no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .camera import relative_pose, scale_intrinsics, scaled_size
from .geometry import pixel_rays
from .options import PatchMatchOptions
from .scorers import PhotometricInputs, Scorer, SourceDepths, WarpGeometry, make_scorer
from .scoring import bilateral_weights, support_offsets
from .search_space import LOCAL_PROPAGATION, PROPAGATION_OFFSETS, at_last_scale, is_local_stage
from .source_masks import mask_projection, masked_support
from .types import StageProblem, ViewTensors


def rgb_to_gray(image: Tensor) -> Tensor:
    """(3, H, W) RGB in [0, 1] -> (1, H, W) luma (ITU-R 601 weights)."""
    w = image.new_tensor([0.299, 0.587, 0.114])
    return (image * w[:, None, None]).sum(dim=0, keepdim=True)


def make_view_tensors(
    image_u8: np.ndarray,
    K: np.ndarray,
    cam_T_world: np.ndarray,
    scale: float,
    features: Tensor | None = None,
    coplanarity: Tensor | None = None,
    device: str | torch.device = "cpu",
) -> ViewTensors:
    """One view at `scale` of its working resolution.

    image_u8: (H, W, 3) uint8 RGB at working size; K: (3, 3) working intrinsics ((0, 0) centre
    convention); cam_T_world: (4, 4) world-to-camera; features (C, h, w) / coplanarity (9, h, w):
    optional maps, resized bilinearly to (h, w) = scaled_size(H, W, scale) when they differ.
    Returns ViewTensors with image (3, h, w) float32 in [0, 1] (area-resampled), K scaled by
    (w / W, h / H).
    """
    img = np.asarray(image_u8)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image_u8 must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    H, W = img.shape[:2]
    h, w = scaled_size(H, W, scale)
    if (h, w) != (H, W):
        interp = cv2.INTER_AREA if h < H else cv2.INTER_LINEAR
        img = cv2.resize(img, (w, h), interpolation=interp)
    Ks = scale_intrinsics(np.asarray(K, dtype=np.float64), w / W, h / H)
    image = torch.from_numpy(np.ascontiguousarray(img)).to(device).permute(2, 0, 1).float() / 255.0

    def _fit(x):
        if x is None:
            return None
        x = torch.as_tensor(x).to(device=device, dtype=torch.float32)
        if tuple(x.shape[-2:]) != (h, w):
            x = F.interpolate(x[None], size=(h, w), mode="bilinear", align_corners=False)[0]
        return x

    return ViewTensors(
        image=image,
        K=torch.as_tensor(Ks, dtype=torch.float32, device=device),
        cam_T_world=torch.as_tensor(np.asarray(cam_T_world), dtype=torch.float32, device=device),
        features=_fit(features),
        coplanarity=_fit(coplanarity),
    )


@dataclass
class StageContext:
    """Per-stage constants of one reference view (built by `build_context`).

    H, W: reference size; rays (3, H, W) = K_ref^-1 [u, v, 1]; K_ref (3, 3); K_src (S, 3, 3);
    src_T_ref (S, 4, 4); depth_range (min, max); offsets (Q, 2);
    support (Q, H, W) base support weights (coplanarity or bilateral); ref (C, H, W) and src
    (S, C, Hs, Ws): features (learned) or intensities (ncc, C = 1); src_depth: per source a
    previous-stage depth map (Hm, Wm) or None; K_src_map: per source (3, 3) intrinsics of that map.
    src_mask (S, Hs, Ws) bool and mask_projection (A (S, 3, H, W), t (S, 3), see
    `source_masks.mask_projection`): the source masks and where reference pixels land in the
    sources, both None when no source has a mask. prior: the planar prior (depth, normal, mask)
    or None (set by the stage driver). scorer: the photometric `Scorer` of the stage
    (correlation or ncc, plain or fused, chosen once by `make_scorer`); reprojection: the
    geometric one (None without previous-stage source maps).
    """

    options: PatchMatchOptions
    stage: int
    H: int
    W: int
    rays: Tensor
    K_ref: Tensor
    K_src: Tensor
    src_T_ref: Tensor
    depth_range: tuple[float, float]
    offsets: Tensor
    support: Tensor
    ref: Tensor
    src: Tensor
    src_centres: Tensor
    src_depth: list[Tensor | None] = field(default_factory=list)
    K_src_map: list[Tensor | None] = field(default_factory=list)
    model: object = None
    prior: tuple[Tensor, Tensor, Tensor] | None = None
    src_mask: Tensor | None = None  # S x Hs x Ws bool, True = may support a match (pipeline/source_masks.py)
    mask_projection: tuple[Tensor, Tensor] | None = None  # source_masks.mask_projection, with src_mask
    scorer: Scorer | None = None
    reprojection: Scorer | None = None
    _propagation: tuple[Tensor, Tensor] | None = field(default=None, repr=False)

    def propagation_tables(self) -> tuple[Tensor, Tensor]:
        """(index (P, H*W) int64 flat source pixel of each propagated neighbour, border
        replicated; rays (P, 3, H, W) of those neighbours), built once per stage: the
        PROPAGATION_OFFSETS, or at a 'local' last stage only its LOCAL_PROPAGATION ones."""
        if self._propagation is None:
            offsets = PROPAGATION_OFFSETS
            if is_local_stage(self.options, self.stage):
                offsets = [PROPAGATION_OFFSETS[i] for i in LOCAL_PROPAGATION]
            dev = self.rays.device
            v = torch.arange(self.H, device=dev)[:, None]
            u = torch.arange(self.W, device=dev)[None, :]
            index = torch.stack([
                ((v + dy).clamp(0, self.H - 1) * self.W + (u + dx).clamp(0, self.W - 1)).reshape(-1)
                for dx, dy in offsets
            ])
            rays = self.rays.reshape(3, -1)[:, index].reshape(3, len(offsets), self.H, self.W)
            self._propagation = (index, rays.transpose(0, 1).contiguous())
        return self._propagation

    @property
    def num_sources(self) -> int:
        return int(self.K_src.shape[0])

    @property
    def use_geometric(self) -> bool:
        return any(d is not None for d in self.src_depth)


def build_context(options: PatchMatchOptions, problem: StageProblem, model=None) -> StageContext:
    """Precompute the stage constants of `problem` (see StageContext)."""
    ref = problem.ref
    if not problem.sources:
        raise ValueError("StageProblem needs at least one source view")
    dev = ref.image.device
    H, W = ref.hw
    K_ref = ref.K.float()
    K_src = torch.stack([s.K.float() for s in problem.sources])
    src_T_ref = _relative_poses(problem, dev)
    sizes = {s.hw for s in problem.sources}
    if len(sizes) != 1:
        raise ValueError(f"source views at one stage must share one size, got {sorted(sizes)}")
    feat_ref, feat_src, offsets, support = _matching_inputs(options, problem, model, dev)
    support = masked_support(support, ref.mask, offsets)  # masked reference pixels never support
    src_mask = _source_masks(problem, dev)
    R = src_T_ref[:, :3, :3]
    t = src_T_ref[:, :3, 3]
    centres = -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)  # S x 3, source centres (ref frame)
    src_depth, K_map = _previous_source_depths(options, problem, dev)
    dmin, dmax = float(problem.depth_range[0]), float(problem.depth_range[1])
    if not (0 < dmin < dmax):
        raise ValueError(f"depth_range must satisfy 0 < min < max, got {problem.depth_range}")
    geometry = WarpGeometry(K_ref, K_src, src_T_ref)
    scorer, reprojection = _stage_scorers(options, model, dev, geometry, feat_ref, feat_src, support,
                                          src_depth, K_map)
    rays = pixel_rays(K_ref, H, W)
    return StageContext(
        options=options,
        stage=int(problem.stage),
        H=H,
        W=W,
        rays=rays,
        K_ref=K_ref,
        K_src=K_src,
        src_T_ref=src_T_ref,
        depth_range=(dmin, dmax),
        offsets=offsets,
        support=support,
        ref=feat_ref,
        src=feat_src,
        src_centres=centres,
        src_depth=src_depth,
        K_src_map=K_map,
        model=model,
        src_mask=src_mask,
        mask_projection=None if src_mask is None else mask_projection(K_src, src_T_ref, rays),
        scorer=scorer,
        reprojection=reprojection,
    )


def _relative_poses(problem: StageProblem, device) -> Tensor:
    """(S, 4, 4) float32 source-from-reference poses of the problem's sources."""
    ref_T_world = problem.ref.cam_T_world.double().cpu().numpy()
    return torch.stack(
        [
            torch.as_tensor(
                relative_pose(s.cam_T_world.double().cpu().numpy(), ref_T_world),
                dtype=torch.float32,
                device=device,
            )
            for s in problem.sources
        ]
    )


def _matching_inputs(options: PatchMatchOptions, problem: StageProblem, model, device
                     ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(ref (C, H, W), src (S, C, Hs, Ws), offsets (Q, 2), support (Q, H, W)) of the scorer:
    learned: the views' features, the 3x3 dilated support pattern and the reference coplanarity;
    ncc: the views' intensities, the ncc window and its bilateral weights."""
    ref = problem.ref
    if options.scorer == "learned":
        if model is None:
            raise ValueError("scorer 'learned' needs a model")
        if ref.features is None or ref.coplanarity is None or any(s.features is None for s in problem.sources):
            raise ValueError("scorer 'learned' needs features for all views and the reference coplanarity")
        feat_ref = ref.features.float()
        feat_src = torch.stack([s.features.float() for s in problem.sources])
        offsets = support_offsets(options.support_dilation_px, 1, device=device)
        support = ref.coplanarity.float()
    else:
        feat_ref = rgb_to_gray(ref.image.float())
        feat_src = torch.stack([rgb_to_gray(s.image.float()) for s in problem.sources])
        offsets = ncc_window_offsets(options, problem.stage, device)
        support = bilateral_weights(feat_ref, offsets, options.ncc_sigma_color, options.ncc_sigma_spatial_px)
    return feat_ref, feat_src, offsets, support


def ncc_window_offsets(options: PatchMatchOptions, stage: int, device=None) -> Tensor:
    """Offsets (Q, 2) int64 (dx, dy) of the ncc scorer's window at `stage`: the 3x3 pattern with
    support_dilation_px spacing (radius 1), else the (2r+1)^2 window with ncc_window_step_px
    spacing; at the last stage's resolution with last_stage_window 'checker', the samples whose
    window coordinates (i, j) have an even sum (centre kept, row-major, centre at Q // 2)."""
    radius = options.ncc_window_radius
    if radius == 1:
        return support_offsets(options.support_dilation_px, 1, device=device)
    step = options.ncc_window_step_px
    offsets = support_offsets(step, radius, device=device)
    if options.last_stage_window == "checker" and at_last_scale(options, stage):
        offsets = offsets[(offsets // step).sum(dim=1) % 2 == 0]
    return offsets


def _source_masks(problem: StageProblem, device) -> Tensor | None:
    """(S, Hs, Ws) bool masks of the sources (all True for a source without one), or None when
    no source has a mask."""
    if not any(s.mask is not None for s in problem.sources):
        return None
    return torch.stack([torch.ones(s.hw, dtype=torch.bool, device=device) if s.mask is None
                        else s.mask.to(device).bool() for s in problem.sources])


def _previous_source_depths(options: PatchMatchOptions, problem: StageProblem, device
                            ) -> tuple[list[Tensor | None], list[Tensor | None]]:
    """Per source, its previous-stage depth map (Hm, Wm) and the (3, 3) intrinsics of that map,
    both None where geometric consistency has none (off, stage 0, or no map for the source)."""
    src_depth: list[Tensor | None] = []
    K_map: list[Tensor | None] = []
    use_geo = options.geometric_consistency and problem.stage > 0 and problem.prev_sources is not None
    for i, s in enumerate(problem.sources):
        prev = problem.prev_sources[i] if use_geo and i < len(problem.prev_sources) else None
        if prev is None:
            src_depth.append(None)
            K_map.append(None)
            continue
        d = prev.depth.to(device).float()
        hm, wm = d.shape
        hs, ws = s.hw
        src_depth.append(d)
        K_map.append(torch.as_tensor(scale_intrinsics(s.K.double().cpu().numpy(), wm / ws, hm / hs),
                                     dtype=torch.float32, device=device))
    return src_depth, K_map


def _stage_scorers(options: PatchMatchOptions, model, device, geometry: WarpGeometry, feat_ref: Tensor,
                   feat_src: Tensor, support: Tensor, src_depth: list[Tensor | None],
                   K_map: list[Tensor | None]) -> tuple[Scorer, Scorer | None]:
    """The stage's photometric scorer and its geometric one (None without previous-stage source
    maps), plain or fused: the fused kernels are forward-only, so inputs or a model that carry
    gradients (training) need the plain path."""
    needs_grad = torch.is_grad_enabled() and (
        support.requires_grad or feat_ref.requires_grad or feat_src.requires_grad
        or (options.scorer == "learned" and any(p.requires_grad for p in model.parameters()))
    )
    groups = model.num_groups if options.scorer == "learned" else 1
    scorer = make_scorer(options, device, needs_grad, PhotometricInputs(feat_ref, feat_src, geometry, groups))
    reprojection = None
    if any(d is not None for d in src_depth):
        maps = SourceDepths(geometry, tuple(src_depth), tuple(K_map), options.geometric_sampling,
                            options.geometric_max_px)
        reprojection = make_scorer(options, device, needs_grad, maps)
    return scorer, reprojection
