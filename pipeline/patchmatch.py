"""Coarse-to-fine PatchMatch inference (paper Sec. 3): one iteration, one stage, all stages.

Owns plane initialisation, candidate propagation and perturbation, pixelwise view selection,
candidate scoring (photometric and geometric through the stage's `pipeline.scorers`, paper Eq. 5) and
candidate selection (argmin at inference, sampled with log-probabilities for REINFORCE training).
Pure tensor functions; no file or store access (the service reads/writes the maps).

A plane per reference pixel is (depth d (H, W), unit normal n (3, H, W), reference frame, facing
the camera). Candidates are stacked along a leading N axis: index 0 is always the current plane.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .camera import nearest_network_scale, relative_pose, scale_intrinsics, scaled_size
from .geometry import (
    face_camera,
    perturb_normals,
    pixel_rays,
    propagate_plane_depth,
    random_normals,
    vec_norm,
)
from .masking import mask_source_scores, masked_support
from .options import PatchMatchOptions
from .scorers import Planes, PhotometricInputs, Scorer, SourceDepths, Support, WarpGeometry, gather_views, make_scorer
from .scoring import adaptive_support_slots, bilateral_weights, learned_score, ncc_to_score, support_offsets
from .types import SceneMeta, StageMaps, StageProblem, ViewTensors

log = logging.getLogger(__name__)

#: neighbour offsets (dx, dy) of candidate propagation (PatchMatch-RL: +-1, +-3, +-5 on row/column)
PROPAGATION_OFFSETS: tuple[tuple[int, int], ...] = tuple(
    [(s * k, 0) for k in (1, 3, 5) for s in (-1, 1)] + [(0, s * k) for k in (1, 3, 5) for s in (-1, 1)]
)
#: random candidates appended after propagation: (d', n), (d, n'), (d', n'), (random d, random n)
NUM_PERTURBED = 4
#: width (in units of 1 - NCC) of the soft visibility weights of the ncc scorer's views
NCC_VIEW_SIGMA = 0.6
#: temperature of the candidate-selection softmax over -score (training policy)
CANDIDATE_TEMPERATURE = 1.0
NUM_CANDIDATES = 1 + len(PROPAGATION_OFFSETS) + NUM_PERTURBED


def _rotate_offsets(offsets, quarter_turns: int) -> tuple[tuple[int, int], ...]:
    out = list(offsets)
    for _ in range(quarter_turns):
        out = [(-dy, dx) for dx, dy in out]
    return tuple(out)


#: adaptive checkerboard propagation (ACMH): 8 sampling regions of offsets (dx, dy), each of odd
#: |dx| + |dy| (the other checkerboard colour): 4 near V-shaped regions of 7 pixels opening up,
#: left, down, right, and 4 far strips of 11 pixels (distance 3, 5, ..., 23) in the same directions
CHECKERBOARD_REGIONS: tuple[tuple[tuple[int, int], ...], ...] = tuple(
    [_rotate_offsets([(0, -1)] + [(s * k, -(k + 1)) for k in (1, 2, 3) for s in (-1, 1)], r) for r in range(4)]
    + [_rotate_offsets([(0, -(2 * k + 1)) for k in range(1, 12)], r) for r in range(4)]
)
#: random refinement candidates of refinement='separate': the 'paired' four plus (random d, n)
#: and (d, random n)
NUM_PERTURBED_SEPARATE = 6


#: last_stage_search 'local': the propagated neighbours kept (indices into PROPAGATION_OFFSETS:
#: the +-1 row and column neighbours; into CHECKERBOARD_REGIONS: the 4 near V-shaped regions)
#: and the perturbations kept (d', n), (d, n'), (d', n') (no random planes)
LOCAL_PROPAGATION = (0, 1, 6, 7)
LOCAL_REGIONS = (0, 1, 2, 3)
NUM_PERTURBED_LOCAL = 3


def is_local_stage(options: PatchMatchOptions, stage: int) -> bool:
    """True when last_stage_search is 'local' and `stage` (not the first) runs at the last
    stage's resolution (the last stage, and any stage before it at that same scale)."""
    return options.last_stage_search == "local" and stage > 0 and options.scales[stage] == options.scales[-1]


def num_perturbed(options: PatchMatchOptions, stage: int | None = None) -> int:
    """Random candidates per pixel after the propagated ones at `stage` (None: a full stage)."""
    if stage is not None and is_local_stage(options, stage):
        return NUM_PERTURBED_LOCAL
    return NUM_PERTURBED if options.refinement == "paired" else NUM_PERTURBED_SEPARATE


def num_candidates(options: PatchMatchOptions, stage: int | None = None) -> int:
    """Candidates per pixel and iteration under `options` at `stage` (None: a stage that is not
    a 'local' last stage), current plane first, not counting the planar prior's plane (appended
    last at stages that have one)."""
    local = stage is not None and is_local_stage(options, stage)
    if options.propagation == "fixed":
        props = len(LOCAL_PROPAGATION) if local else len(PROPAGATION_OFFSETS)
    else:
        props = len(LOCAL_REGIONS) if local else len(CHECKERBOARD_REGIONS)
    return 1 + props + num_perturbed(options, stage)


# ------------------------------------------------------------------------------------------------
# Views
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# Stage context: everything constant over the iterations of one stage
# ------------------------------------------------------------------------------------------------


@dataclass
class StageContext:
    """Per-stage constants of one reference view (built by `build_context`).

    H, W: reference size; rays (3, H, W) = K_ref^-1 [u, v, 1]; K_ref (3, 3); K_src (S, 3, 3);
    src_T_ref (S, 4, 4); inv_range (inv_min, inv_max) of the depth range; offsets (Q, 2);
    support (Q, H, W) base support weights (coplanarity or bilateral); ref (C, H, W) and src
    (S, C, Hs, Ws): features (learned) or intensities (ncc, C = 1); src_depth: per source a
    previous-stage depth map (Hm, Wm) or None; K_src_map: per source (3, 3) intrinsics of that map.
    scorer: the photometric `Scorer` of the stage (correlation or ncc, plain or fused, chosen once
    by `make_scorer`); reprojection: the geometric one (None without previous-stage source maps).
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
    src_mask: Tensor | None = None  # S x Hs x Ws bool, True = may support a match (pipeline/masking.py)
    scorer: Scorer | None = None
    reprojection: Scorer | None = None
    _propagation: tuple[Tensor, Tensor] | None = field(default=None, repr=False)
    _mask_proj: tuple[Tensor, Tensor] | None = field(default=None, repr=False)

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
    src_T_ref = torch.stack(
        [
            torch.as_tensor(
                relative_pose(s.cam_T_world.double().cpu().numpy(), ref.cam_T_world.double().cpu().numpy()),
                dtype=torch.float32,
                device=dev,
            )
            for s in problem.sources
        ]
    )
    sizes = {s.hw for s in problem.sources}
    if len(sizes) != 1:
        raise ValueError(f"source views at one stage must share one size, got {sorted(sizes)}")
    if options.scorer == "learned":
        if model is None:
            raise ValueError("scorer 'learned' needs a model")
        if ref.features is None or ref.coplanarity is None or any(s.features is None for s in problem.sources):
            raise ValueError("scorer 'learned' needs features for all views and the reference coplanarity")
        feat_ref = ref.features.float()
        feat_src = torch.stack([s.features.float() for s in problem.sources])
        offsets = support_offsets(options.support_dilation_px, 1, device=dev)
        support = ref.coplanarity.float()
    else:
        feat_ref = rgb_to_gray(ref.image.float())
        feat_src = torch.stack([rgb_to_gray(s.image.float()) for s in problem.sources])
        radius = options.ncc_window_radius
        step = options.ncc_window_step_px if radius > 1 else options.support_dilation_px
        offsets = support_offsets(step, radius, device=dev)
        support = bilateral_weights(feat_ref, offsets, options.ncc_sigma_color, options.ncc_sigma_spatial_px)
    support = masked_support(support, ref.mask, offsets)  # masked reference pixels never support
    src_mask = None
    if any(s.mask is not None for s in problem.sources):
        src_mask = torch.stack([torch.ones(s.hw, dtype=torch.bool, device=dev) if s.mask is None
                                else s.mask.to(dev).bool() for s in problem.sources])
    R = src_T_ref[:, :3, :3]
    t = src_T_ref[:, :3, 3]
    centres = -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)  # S x 3, source centres (ref frame)
    src_depth: list[Tensor | None] = []
    K_map: list[Tensor | None] = []
    use_geo = options.geometric_consistency and problem.stage > 0 and problem.prev_sources is not None
    for i, s in enumerate(problem.sources):
        prev = problem.prev_sources[i] if use_geo and i < len(problem.prev_sources) else None
        if prev is None:
            src_depth.append(None)
            K_map.append(None)
            continue
        d = prev.depth.to(dev).float()
        hm, wm = d.shape
        hs, ws = s.hw
        src_depth.append(d)
        K_map.append(torch.as_tensor(scale_intrinsics(s.K.double().cpu().numpy(), wm / ws, hm / hs), dtype=torch.float32, device=dev))
    dmin, dmax = float(problem.depth_range[0]), float(problem.depth_range[1])
    if not (0 < dmin < dmax):
        raise ValueError(f"depth_range must satisfy 0 < min < max, got {problem.depth_range}")
    # one scorer per stage, plain or fused; the fused kernels are forward-only, so inputs or a
    # model that carry gradients (training) need the plain path
    needs_grad = torch.is_grad_enabled() and (
        support.requires_grad or feat_ref.requires_grad or feat_src.requires_grad
        or (options.scorer == "learned" and any(p.requires_grad for p in model.parameters()))
    )
    geometry = WarpGeometry(K_ref, K_src, src_T_ref)
    groups = model.num_groups if options.scorer == "learned" else 1
    scorer = make_scorer(options, dev, needs_grad, PhotometricInputs(feat_ref, feat_src, geometry, groups))
    reprojection = None
    if any(d is not None for d in src_depth):
        maps = SourceDepths(geometry, tuple(src_depth), tuple(K_map), options.geometric_sampling,
                            options.geometric_max_px)
        reprojection = make_scorer(options, dev, needs_grad, maps)
    return StageContext(
        options=options,
        stage=int(problem.stage),
        H=H,
        W=W,
        rays=pixel_rays(K_ref, H, W),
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
        scorer=scorer,
        reprojection=reprojection,
    )


# ------------------------------------------------------------------------------------------------
# Initialisation and candidates
# ------------------------------------------------------------------------------------------------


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
        j = _argmin0(stack)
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


# ------------------------------------------------------------------------------------------------
# Planar prior (ACMP)
# ------------------------------------------------------------------------------------------------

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


# ------------------------------------------------------------------------------------------------
# Scoring
# ------------------------------------------------------------------------------------------------


def photometric_scores(
    ctx: StageContext,
    planes: Planes,
    support: Support,
    need_corr: bool = False,
    selected: Tensor | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Per-view photometric log-disbelief (S, N, H, W) in [0, S_max] of candidate planes (N) with
    supporting pixels `support` (dense or compact), by the stage's scorer. Also returns the
    learned correlations of candidate 0 (S, G, H, W) when need_corr (learned scorer; None for ncc).

    selected (k, H, W): score against those per-pixel sources only, (k, N, H, W) (fused kernels
    warp just those; plain paths compute all and gather).
    """
    o = ctx.options
    if selected is None:
        raw = ctx.scorer.full(planes, support)
    else:
        raw = ctx.scorer.selected(planes, support, selected)
    if o.scorer == "ncc":
        return mask_source_scores(ctx, ncc_to_score(raw, o.score_max), planes.depth, selected), None
    score = mask_source_scores(ctx, learned_score(ctx.model, raw), planes.depth, selected)
    return score, (raw[:, 0] if need_corr else None)


def geometric_errors(ctx: StageContext, depth: Tensor, selected: Tensor | None = None) -> Tensor | None:
    """Capped forward-backward reprojection errors min(E_i, G_max) (S, N, H, W) of candidate
    depths (N, H, W) through the sources' previous-stage depth (G_max where missing/invalid), or
    None when geometric consistency is off for this stage. With selected (k, H, W) per-pixel
    source indices: (k, N, H, W) through those sources only (the fused CPU kernel computes just
    those when every source has a map of one size; otherwise all are computed and gathered)."""
    if ctx.reprojection is None:
        return None
    planes = Planes(depth)
    if selected is None:
        e = ctx.reprojection.full(planes)
    else:
        e = ctx.reprojection.selected(planes, None, selected)
    return e.clamp_max(ctx.options.geometric_max_px)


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


def _argmin0(x: Tensor) -> Tensor:
    """argmin over dim 0 (first minimum on ties) via torch.min, which on CPU is ~10x faster
    than torch.argmin over a leading dimension (measured on (17, 180, 270) float32)."""
    return torch.min(x, dim=0).indices


def geometric_weight(options: PatchMatchOptions) -> float:
    """Weight w of min(E, G_max) in the candidate score. learned: options.resolved_geometric_weight().
    ncc: the resolved weight is relative to the ACMM cost 1 - NCC in [0, 2] (ACMM: 0.2), so it is
    scaled by S_max / 2 like the photometric score."""
    w = options.resolved_geometric_weight()
    if options.scorer == "ncc":
        w = w * options.score_max / 2.0
    return w


@dataclass
class IterationResult:
    """One PatchMatch iteration's output.

    depth (H, W), normal (3, H, W), visibility (S, H, W), score (H, W): the selected planes.
    candidate_depth (N, H, W), candidate_normal (N, 3, H, W), candidate_score (N, H, W): all
    scored candidates (for the training losses); chosen (H, W) int64 candidate index.
    candidate_log_prob (H, W) and view_log_prob (H, W): log-probabilities of the chosen
    candidate / view selection under the policies (only when sampled, else None); both carry
    gradients w.r.t. features, support weights and network outputs when grad is enabled.
    """

    depth: Tensor
    normal: Tensor
    visibility: Tensor
    score: Tensor
    candidate_depth: Tensor
    candidate_normal: Tensor
    candidate_score: Tensor
    chosen: Tensor
    candidate_log_prob: Tensor | None = None
    view_log_prob: Tensor | None = None


def patchmatch_iteration(
    ctx: StageContext,
    depth: Tensor,
    normal: Tensor,
    iteration: int,
    generator: torch.Generator | None = None,
    sample: bool = False,
    epsilon: float = 0.0,
    prev_visibility: Tensor | None = None,
) -> IterationResult:
    """One PatchMatch iteration: view selection, propagation, scoring, selection.

    depth (H, W), normal (3, H, W): current planes. iteration: index within the stage (controls
    the perturbation size). sample=False: argmin selection (inference). sample=True (training):
    views by Gumbel top-k from the view logits, candidate by epsilon-greedy over
    softmax(-score / CANDIDATE_TEMPERATURE) (sampled with probability `epsilon`, else argmin);
    log-probabilities returned. prev_visibility (S, H, W): the previous iteration's view weights,
    the prior of view_selection 'joint' (inference only; training keeps the per-plane selection).
    Scores: S = sum_i v_i (S_pho_i + w min(E_i, G_max)) (paper Eq. 5, w = resolved geometric
    weight; the geometric part only when the context has previous-stage source depths).
    """
    o = ctx.options
    checker = o.propagation == "checkerboard"
    joint = o.view_selection == "joint" and o.scorer == "ncc" and not sample
    if not checker:
        cd, cn = propose_candidates(ctx, depth, normal, iteration, generator)
    support = Support(ctx.offsets, ctx.support)
    Q = ctx.offsets.shape[0]
    if o.adaptive_sampling_k < 8 and Q > 1:
        # k of the 8 non-centre supports of the 3x3 pattern; the same fraction of a denser window
        keep = max(1, round(o.adaptive_sampling_k * (Q - 1) / 8))
        drawn = adaptive_support_slots(ctx.support, keep, generator, centre=Q // 2)
        if drawn is not None:
            support = Support(ctx.offsets, drawn[1], slots=drawn[0])
    # View selection needs the current plane on every source; the other candidates are scored
    # on the k selected views only (the others get zero visibility, so scoring them would be
    # wasted work: (S - k) / S of the warps, and for the learned scorer of its MLP too).
    cur_d = depth.clamp(*ctx.depth_range)[None]
    pho0, corr0 = photometric_scores(ctx, Planes(cur_d, normal[None]), support, need_corr=o.scorer == "learned")
    sel = select_views(ctx, pho0[:, 0], corr0, depth, normal, sample=sample, generator=generator)
    vis_sel = sel.visibility.gather(0, sel.selected)  # k x H x W
    pho0_sel = pho0[:, 0].gather(0, sel.selected)[:, None]  # k x 1 x H x W
    if checker:
        # the sampling regions rank the neighbours by the current planes' own aggregated cost
        geo0 = geometric_errors(ctx, cur_d, sel.selected)
        total0 = pho0_sel if geo0 is None else pho0_sel + geometric_weight(o) * geo0
        cost0 = (vis_sel[:, None] * total0).sum(dim=0)[0]
        cd, cn = propose_candidates(ctx, depth, normal, iteration, generator, cost=cost0)
    if joint:
        # propagated planes on every source, then the views from all hypotheses
        P = num_candidates(o, ctx.stage) - 1 - num_perturbed(o, ctx.stage)
        pho_prop, _ = photometric_scores(ctx, Planes(cd[1 : P + 1], cn[1 : P + 1]), support)
        sel = joint_view_selection(ctx, torch.cat([pho0, pho_prop], dim=1), iteration, sel, prev_visibility)
        vis_sel = sel.visibility.gather(0, sel.selected)
        pho_pert, _ = photometric_scores(ctx, Planes(cd[P + 1 :], cn[P + 1 :]), support, selected=sel.selected)
        pho_sel = torch.cat([gather_views(torch.cat([pho0, pho_prop], dim=1), sel.selected), pho_pert], dim=1)
        if checker and geo0 is not None:
            geo0 = geometric_errors(ctx, cur_d, sel.selected)
    else:
        pho_rest, _ = photometric_scores(ctx, Planes(cd[1:], cn[1:]), support, selected=sel.selected)
        pho_sel = torch.cat([pho0_sel, pho_rest], dim=1)  # k x N x H x W
    total = pho_sel
    if checker:
        geo_rest = geometric_errors(ctx, cd[1:], sel.selected)
        geo = None if geo0 is None else torch.cat([geo0, geo_rest], dim=1)
    else:
        geo = geometric_errors(ctx, cd, sel.selected)  # k x N x H x W
    if geo is not None:
        total = total + geometric_weight(o) * geo
    score = (vis_sel[:, None] * total).sum(dim=0)  # N x H x W
    if ctx.prior is not None:
        score = score + prior_penalty(ctx, cd, cn)
    cand_lp = None
    if sample:
        logp = torch.log_softmax(-score / CANDIDATE_TEMPERATURE, dim=0)
        greedy = _argmin0(score.detach())
        u = torch.rand(greedy.shape, generator=generator, device=greedy.device)
        gum = torch.rand(score.shape, generator=generator, device=greedy.device).clamp(1e-12, 1 - 1e-7)
        drawn = torch.argmax(logp.detach() - torch.log(-torch.log(gum)), dim=0)
        chosen = torch.where(u < epsilon, drawn, greedy)
        cand_lp = torch.gather(logp, 0, chosen[None])[0]
    else:
        chosen = _argmin0(score.detach())
    idx = chosen[None]
    new_d = torch.gather(cd, 0, idx)[0]
    new_n = torch.gather(cn, 0, idx[:, None].expand(1, 3, -1, -1))[0]
    new_s = torch.gather(score, 0, idx)[0]
    return IterationResult(
        depth=new_d.detach(),
        normal=new_n.detach(),
        visibility=sel.visibility,
        score=new_s,
        candidate_depth=cd,
        candidate_normal=cn,
        candidate_score=score,
        chosen=chosen,
        candidate_log_prob=cand_lp,
        view_log_prob=sel.log_prob,
    )


# ------------------------------------------------------------------------------------------------
# Stage and scene drivers
# ------------------------------------------------------------------------------------------------


def stage_seed(seed: int, stage: int, view: int) -> int:
    """Seed of the random initialisation and perturbations of one (stage, view) problem.

    The one derivation of patchflow: `run_stage` as a library and the service's stage task both
    use it, so they give the same maps for the same options. It depends on
    `PatchMatchOptions.seed`, the stage and the reference view index only, so results do not
    depend on which worker runs a task or in which order tasks run. Distinct for every stage
    < 7919 and view < 104 729 of one seed (7919 and 104 729 are primes).
    """
    return int(seed) * 1_000_003 + int(stage) * 7919 + int(view) * 104_729


def stage_generator(options: PatchMatchOptions, stage: int, device, view: int = 0) -> torch.Generator:
    """torch.Generator on `device` seeded with `stage_seed(options.seed, stage, view)`."""
    g = torch.Generator(device=device)
    g.manual_seed(stage_seed(options.seed, stage, view))
    return g


def run_stage(
    options: PatchMatchOptions, problem: StageProblem, model=None, generator: torch.Generator | None = None
) -> StageMaps:
    """Run all iterations of one stage for one reference view (inference, no gradients).

    Stage 0 starts from random planes; later stages from the nearest-upsampled `prev_ref`.
    Geometric consistency uses `prev_sources` when options.geometric_consistency and stage > 0.
    generator: default `stage_generator(options, problem.stage, device, problem.extra["view"])`
    (view 0 when `extra` names none).
    Returns StageMaps at the reference view's resolution.
    """
    dev = problem.ref.image.device
    if generator is None:
        generator = stage_generator(options, problem.stage, dev, problem.extra.get("view", 0))
    with torch.no_grad():
        ctx = build_context(options, problem, model)
        if options.planar_prior and problem.stage > 0 and problem.prev_ref is not None:
            ctx.prior = planar_prior(ctx, problem.prev_ref)
        if problem.stage == 0 or problem.prev_ref is None:
            depth, normal = init_planes(ctx, generator)
        else:
            depth, normal = upsample_planes(problem.prev_ref, ctx, generator)
        n_iter = options.iterations_per_scale[problem.stage]
        res = None
        for it in range(n_iter):
            res = patchmatch_iteration(ctx, depth, normal, it, generator,
                                       prev_visibility=None if res is None else res.visibility)
            depth, normal = res.depth, res.normal
        return StageMaps(
            depth=depth.float().contiguous(),
            normal=normal.float().contiguous(),
            visibility=res.visibility.float().contiguous(),
            score=res.score.float().contiguous(),
        )


def reconstruct_views(
    options: PatchMatchOptions,
    meta: SceneMeta,
    images: list[np.ndarray],
    model=None,
    views: list[int] | None = None,
    progress=None,
    device: str | torch.device = "cpu",
) -> dict[int, StageMaps]:
    """All stages for the given views (default meta.ref_views), everything in memory.

    images: per scene view (index as in meta) (H, W, 3) uint8 RGB at working size (entries of
    views nobody uses may be None). Stage-major: every view finishes stage k before any starts
    stage k + 1, so geometric consistency sees the sources' stage-k maps (a source outside
    `views` has none and contributes the constant G_max). learned: features via model.extract.
    progress: optional callable(stage, view) called after each (stage, view).
    Returns the finest-stage maps per view.
    """
    views = list(meta.ref_views if views is None else views)
    needed = sorted(set(views) | {j for v in views for j in meta.sources(v)})
    feats: dict[int, tuple[list[Tensor], list[Tensor]]] = {}
    if options.scorer == "learned":
        if model is None:
            raise ValueError("scorer 'learned' needs a model")
        with torch.no_grad():
            for j in needed:
                img = torch.from_numpy(np.ascontiguousarray(images[j])).to(device).permute(2, 0, 1).float()[None] / 255
                f, c = model.extract(img)
                feats[j] = ([x[0] for x in f], [x[0] for x in c])
    prev: dict[int, StageMaps] = {}
    for stage, scale in enumerate(options.scales):
        cur: dict[int, StageMaps] = {}
        si = nearest_network_scale(scale) if options.scorer == "learned" else None

        def vt(j):
            f = c = None
            if si is not None:
                f, c = feats[j][0][si], feats[j][1][si]
            return make_view_tensors(images[j], meta.K[j], meta.cam_T_world[j], scale, f, c, device)

        cache = {j: vt(j) for j in needed}
        for v in views:
            srcs = meta.sources(v)
            problem = StageProblem(
                stage=stage,
                ref=cache[v],
                sources=[cache[j] for j in srcs],
                depth_range=(float(meta.depth_ranges[v][0]), float(meta.depth_ranges[v][1])),
                prev_ref=prev.get(v),
                prev_sources=[prev.get(j) for j in srcs] if stage > 0 else None,
                extra={"view": v},
            )
            cur[v] = run_stage(options, problem, model)
            if progress is not None:
                progress(stage, v)
        prev = cur
    return prev
