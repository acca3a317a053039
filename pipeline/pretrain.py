"""Supervised pre-training of the learned scorer (before the REINFORCE fine-tuning of
`pipeline/train.py`).

One pre-training step sees one sample (a reference crop and its full-size sources with
ground-truth depth and normals) and needs no PatchMatch episode:
- features and the reference coplanarity are computed once (the expensive part);
- at each network scale a random subset of ground-truth pixels is drawn and, per pixel, the
  candidate set of one PatchMatch iteration is formed around a simulated mid-run state (the
  ground-truth plane perturbed, partly replaced by random planes): the current plane, the 12
  propagated neighbour planes (`pipeline.search_space.PROPAGATION_OFFSETS`, re-intersected with
  the pixel's ray), the perturbed and random planes, plus the ground-truth plane;
- candidate classification: cross-entropy between softmax(-score) over those candidates and
  their ground-truth likelihoods (paper Sec. 3.2), the score being the engine's
  visibility-weighted per-view log-disbelief (views chosen by the model's view scorer at the
  current plane, top-k + softmax as at inference);
- view selection: binary cross-entropy of the view logits at the ground-truth plane against
  visibility labels (the ground-truth point projects inside the source and, where the source
  has depth, agrees with it within `visibility_rel_tol`; unknown where the source depth is 0);
- coplanarity: MSE against the ground-truth targets (`pipeline.losses.coplanarity_targets`)
  over the whole map.
Correlations are computed at the drawn pixels only (same warp, validity and group-wise
correlation as `pipeline.scoring.support_correlation`), which is what makes a step cheap.

Pure tensors: no file I/O (data sets live in `service/datasets.py`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor

from patchflow.pipeline.camera import relative_pose, scale_intrinsics, scaled_size
from patchflow.pipeline.geometry import (
    MIN_Z,
    face_camera,
    perturb_normals,
    pixel_rays,
    propagate_plane_depth,
    random_normals,
    support_depths,
)
from patchflow.pipeline.losses import coplanarity_loss, coplanarity_targets, plane_likelihood
from patchflow.pipeline.networks import (
    NETWORK_SCALES,
    PatchflowModel,
    attention_support_weights,
    centre_features,
    normalize_groups,
    resize_to,
)
from patchflow.pipeline.options import FrozenModel
from patchflow.pipeline.patchmatch import CANDIDATE_TEMPERATURE
from patchflow.pipeline.search_space import PROPAGATION_OFFSETS
from patchflow.pipeline.train import downsample_ground_truth as ground_truth_at


class PretrainOptions(FrozenModel):
    """Options of the supervised pre-training stage."""

    crop_height: int = Field(288, ge=32, le=2048, description="Reference crop height, pixels.")
    crop_width: int = Field(384, ge=32, le=2048, description="Reference crop width, pixels.")
    scale_weights: tuple[float, float, float] = Field(
        (0.5, 1.0, 1.0), description="Loss weight of the scales 1/8, 1/4, 1/2."
    )
    pixels_per_scale: int = Field(512, ge=16, le=1 << 20, description="Ground-truth pixels drawn per scale.")
    num_selected_views: int = Field(3, ge=1, le=16, description="Views kept per pixel (as inference).")
    support_dilation_px: int = Field(3, ge=1, le=8, description="Dilation of the 3x3 supporting pattern.")
    state_noise: tuple[float, float] = Field(
        (0.002, 0.08), description="Range (log-uniform) of the simulated state's inverse-depth noise, "
        "fraction of the inverse depth range."
    )
    state_normal_deg: float = Field(30.0, gt=0, le=90, description="Simulated state's normal noise, degrees.")
    state_random_fraction: float = Field(0.2, ge=0, le=1, description="State pixels replaced by random planes.")
    perturbation: float = Field(0.05, gt=0, le=1, description="Candidate inverse-depth perturbation (fraction of range).")
    perturbation_deg: float = Field(15.0, gt=0, le=90, description="Candidate normal perturbation, degrees.")
    sigma_depth_rel: tuple[float, float, float] = Field(
        (0.04, 0.02, 0.01), description="Likelihood sigma of the relative depth error per scale."
    )
    sigma_normal_deg: tuple[float, float, float] = Field(
        (25.0, 15.0, 10.0), description="Likelihood sigma of the normal angle per scale, degrees."
    )
    visibility_rel_tol: float = Field(0.03, gt=0, le=1, description="Relative depth agreement of a visible source.")
    weight_candidate_ce: float = Field(1.0, ge=0, description="Weight of the candidate cross-entropy.")
    weight_view: float = Field(0.5, ge=0, description="Weight of the view-selection BCE.")
    weight_coplanarity: float = Field(1.0, ge=0, description="Weight of the coplanarity MSE.")
    coplanarity_rel_tol: float = Field(0.01, gt=0, le=1, description="Relative tolerance of coplanarity targets.")
    learning_rate: float = Field(1e-3, gt=0, le=1, description="Adam learning rate.")
    source_gradients: bool = Field(
        False, description="Backpropagate through the sources' features as well. Off (default): the "
        "sources' features are a stop-gradient target and the shared feature network learns through "
        "the reference crop only, which makes a 288x384 step with 4 whole 360x540 sources about 2x "
        "faster on CPU (benchmarks/pretrain_speed.py)."
    )
    grad_clip: float = Field(1.0, gt=0, description="Gradient norm clip.")
    seed: int = Field(0, ge=0, description="Seed of pixel draws and simulated states.")


@dataclass
class PretrainSample:
    """A reference view (possibly a crop) with full-size sources and ground truth.

    ref_image (3, h, w) and src_images (S, 3, Hs, Ws) float in [0, 1]; K_ref (3, 3) at (h, w),
    K_src (S, 3, 3) at (Hs, Ws) ((0, 0) pixel centres); ref_T_world (4, 4), src_T_world (S, 4, 4)
    world-to-camera; depth (h, w) (0 = no label) and normal (3, h, w) of the reference (camera
    frame); src_depth (S, Hs, Ws) or None: source depths for visibility labels (0 = unknown);
    depth_range (min, max); names: image names (reference first), for bookkeeping;
    depth_sigma_floor: the least relative depth sigma of the candidate likelihood for this
    sample (the precision of its labels against the image geometry: 0 for exact depth, a few
    percent for sensor depth), applied over `PretrainOptions.sigma_depth_rel`.
    """

    ref_image: Tensor
    src_images: Tensor
    K_ref: Tensor
    K_src: Tensor
    ref_T_world: Tensor
    src_T_world: Tensor
    depth: Tensor
    normal: Tensor
    src_depth: Tensor | None
    depth_range: tuple[float, float]
    names: tuple[str, ...] = ()
    depth_sigma_floor: float = 0.0

    def to(self, device) -> "PretrainSample":
        return dataclasses.replace(
            self, ref_image=self.ref_image.to(device), src_images=self.src_images.to(device),
            K_ref=self.K_ref.to(device), K_src=self.K_src.to(device), ref_T_world=self.ref_T_world.to(device),
            src_T_world=self.src_T_world.to(device), depth=self.depth.to(device), normal=self.normal.to(device),
            src_depth=None if self.src_depth is None else self.src_depth.to(device),
        )


def from_train_sample(sample, src_depth: Tensor | None = None, names: tuple[str, ...] = ()) -> PretrainSample:
    """PretrainSample of a `pipeline.train.TrainSample` (view 0 the reference, no crop)."""
    return PretrainSample(
        sample.images[0], sample.images[1:], sample.K[0], sample.K[1:], sample.cam_T_world[0],
        sample.cam_T_world[1:], sample.depth, sample.normal, src_depth, sample.depth_range, names,
    )


def random_crop(sample: PretrainSample, h: int, w: int, rng: np.random.Generator) -> PretrainSample:
    """Crop the reference (image, depth, normal, K) to (h, w) at a random place; sources keep
    their full size. A reference smaller than the crop is returned unchanged."""
    H, W = sample.ref_image.shape[-2:]
    if H <= h and W <= w:
        return sample
    h, w = min(h, H), min(w, W)
    y0 = int(rng.integers(0, H - h + 1))
    x0 = int(rng.integers(0, W - w + 1))
    K = sample.K_ref.clone()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return dataclasses.replace(
        sample, ref_image=sample.ref_image[:, y0 : y0 + h, x0 : x0 + w], K_ref=K,
        depth=sample.depth[y0 : y0 + h, x0 : x0 + w], normal=sample.normal[:, y0 : y0 + h, x0 : x0 + w],
    )


# ---------------------------------------------------------------------------------------------
# pixel-list geometry (P pixels handled as a (1, P) image so the map helpers apply)


def _rays_at(K: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """(3, 1, P) rays K^-1 [u, v, 1] of pixels (u, v) (float (P,))."""
    Kinv = torch.linalg.inv(K.double()).to(u.dtype)
    uv1 = torch.stack([u, v, torch.ones_like(u)])
    return (Kinv @ uv1)[:, None, :]


def pixel_support_correlation(
    ref_feat: Tensor, src_feat: Tensor, u: Tensor, v: Tensor, depth: Tensor, normal: Tensor,
    K_ref: Tensor, K_src: Tensor, src_T_ref: Tensor, weights: Tensor, groups: int, dilation: int,
) -> Tensor:
    """Group-wise support correlation of candidate planes at a list of reference pixels.

    ref_feat (C, H, W); src_feat (S, C, Hs, Ws); u, v (P,) int64 pixel columns/rows; depth
    (N, 1, P); normal (N, 3, 1, P); K_ref (3, 3) at (H, W); K_src (S, 3, 3) at (Hs, Ws);
    src_T_ref (S, 4, 4); weights (9, P) support weights (row-major 3x3, dilation `dilation`).
    Returns (S, N, P, G): sum_j weights[j] * valid * mean_{c in g} ref[c, q_j] * bilinear(src[s, c],
    H(q_j)) with the validity rules of `pipeline.scoring.support_correlation`.
    """
    C, H, W = ref_feat.shape
    S, _, Hs, Ws = src_feat.shape
    N = depth.shape[0]
    P = u.shape[0]
    dt = ref_feat.dtype
    cg = C // groups
    rays_p = _rays_at(K_ref, u.to(dt), v.to(dt))
    R = src_T_ref[:, :3, :3].to(dt)
    t = src_T_ref[:, :3, 3].to(dt)
    KR = K_src.to(dt) @ R
    Kt = (K_src.to(dt) @ t.unsqueeze(-1)).squeeze(-1)
    flat_ref = ref_feat.reshape(C, H * W)
    sx = 2.0 / max(Ws - 1, 1)
    sy = 2.0 / max(Hs - 1, 1)
    r = torch.arange(-1, 2, device=u.device) * dilation
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    qu = u[None] + ox.reshape(9, 1)  # 9 x P (row-major supports, centre at 4)
    qv = v[None] + oy.reshape(9, 1)
    inside = (qu >= 0) & (qu < W) & (qv >= 0) & (qv < H)
    lin = qv.clamp(0, H - 1) * W + qu.clamp(0, W - 1)
    ref_q = flat_ref[:, lin.reshape(-1)].reshape(C, 9, P) * inside.to(dt)  # C x 9 x P
    Kinv = torch.linalg.inv(K_ref.double()).to(dt)
    rays_q = (Kinv @ torch.stack([qu.to(dt), qv.to(dt), torch.ones_like(qu, dtype=dt)]).reshape(3, -1)).reshape(3, 9, P)
    d_q = support_depths(depth[None], normal[None], rays_p, rays_q.permute(1, 0, 2).reshape(9, 1, 3, 1, P))[:, :, 0]  # 9 x N x P
    proj = torch.einsum("sij,jqp->sqip", KR, rays_q)  # S x 9 x 3 x P
    x = d_q[None, :, :, None] * proj[:, :, None] + Kt[:, None, None, :, None]  # S x 9 x N x 3 x P
    z = x[:, :, :, 2]
    zc = z.clamp_min(MIN_Z)
    pu = x[:, :, :, 0] / zc
    pv = x[:, :, :, 1] / zc
    valid = (d_q > 0)[None] & (z > MIN_Z) & (pu >= 0) & (pu <= Ws - 1) & (pv >= 0) & (pv <= Hs - 1) & inside[None, :, None]
    grid = torch.stack([pu * sx - 1.0, pv * sy - 1.0], dim=-1).reshape(S, 9 * N, P, 2)
    src_q = F.grid_sample(src_feat, grid, mode="bilinear", padding_mode="border", align_corners=True)  # S C 9N P
    prod = torch.einsum("sgcqnp,gcqp->sgqnp", src_q.reshape(S, groups, cg, 9, N, P),
                        ref_q.reshape(groups, cg, 9, P)) / cg  # S G 9 N P
    acc = (prod * (valid.to(dt) * weights[:, None, :])[:, None]).sum(2)  # S G N P
    return acc.permute(0, 2, 3, 1)  # S x N x P x G


def pixel_priors(X: Tensor, normal: Tensor, src_T_ref: Tensor) -> Tensor:
    """View-selection priors (S, P, 3) of points X (3, P) with normals (3, P) in the reference
    frame, as `pipeline.view_selection.geometric_priors`: triangulation angle, incidence angle,
    log depth ratio."""
    R = src_T_ref[:, :3, :3].to(X.dtype)
    t = src_T_ref[:, :3, 3].to(X.dtype)
    centres = -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)  # S x 3
    to_ref = -X / X.norm(dim=0, keepdim=True).clamp_min(1e-12)
    to_src = centres[:, :, None] - X[None]
    to_src = to_src / to_src.norm(dim=1, keepdim=True).clamp_min(1e-12)
    tri = torch.acos((to_src * to_ref[None]).sum(1).clamp(-1, 1))
    inc = torch.acos((to_src * normal[None]).sum(1).clamp(-1, 1))
    z_src = torch.einsum("sj,jp->sp", R[:, 2], X) + t[:, 2, None]
    d = X[2]
    ratio = torch.log(z_src.clamp_min(1e-6) / d.clamp_min(1e-6)[None])
    return torch.stack([tri, inc, ratio], dim=-1)


def visibility_labels(X: Tensor, K_src: Tensor, src_T_ref: Tensor, src_depth: Tensor | None,
                      size: tuple[int, int], rel_tol: float) -> tuple[Tensor, Tensor]:
    """(label (S, P) float 0/1, known (S, P) bool) of reference points X (3, P): 1 where the
    point projects inside source s (size (Hs, Ws), K_src at that size) in front of it and, with
    src_depth (S, Hm, Wm) (any resolution), agrees with it within rel_tol; unknown where that
    depth is 0."""
    Hs, Ws = size
    R = src_T_ref[:, :3, :3].to(X.dtype)
    t = src_T_ref[:, :3, 3].to(X.dtype)
    Xs = torch.einsum("sij,jp->sip", R, X) + t[:, :, None]
    z = Xs[:, 2]
    uvw = torch.einsum("sij,sjp->sip", K_src.to(X.dtype), Xs)
    pu = uvw[:, 0] / z.clamp_min(MIN_Z)
    pv = uvw[:, 1] / z.clamp_min(MIN_Z)
    inside = (z > MIN_Z) & (pu >= -0.5) & (pu < Ws - 0.5) & (pv >= -0.5) & (pv < Hs - 0.5)
    known = torch.ones_like(inside)
    label = inside.clone()
    if src_depth is not None:
        Hm, Wm = src_depth.shape[-2:]
        mu = ((pu + 0.5) * Wm / Ws - 0.5).round().long().clamp(0, Wm - 1)
        mv = ((pv + 0.5) * Hm / Hs - 0.5).round().long().clamp(0, Hm - 1)
        ds = torch.stack([src_depth[s].reshape(-1)[mv[s] * Wm + mu[s]] for s in range(src_depth.shape[0])])
        has = ds > 0
        agree = (z - ds).abs() < rel_tol * ds
        label = inside & (~has | agree)
        known = ~inside | has
    return label.to(X.dtype), known


# ---------------------------------------------------------------------------------------------
# one step


def _features(model: PatchflowModel, images: Tensor, with_cop: bool):
    """Features (list over scales of (B, C, h, w)) and, with_cop, the coplanarity (list of
    (B, 9, h, w)) exactly as `PatchflowModel.extract` post-processes them."""
    H, W = images.shape[-2:]
    sizes = [scaled_size(H, W, s) for s in NETWORK_SCALES]
    feats = [normalize_groups(centre_features(resize_to(f, hw)), model.num_groups) for f, hw in zip(model.features(images), sizes)]
    cops = None
    if with_cop:
        if model.coplanarity is not None:
            cops = [resize_to(c, hw).clamp(0.0, 1.0) for c, hw in zip(model.coplanarity(images), sizes)]
        else:
            cops = [attention_support_weights(f, model.support_dilation_px) for f in feats]
    return feats, cops


def _candidates(state_d: Tensor, state_n: Tensor, u: Tensor, v: Tensor, K: Tensor, gt_d: Tensor, gt_n: Tensor,
                depth_range: tuple[float, float], o: PretrainOptions, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Candidates (N, 1, P), (N, 3, 1, P) at pixels (u, v) of a state map (h, w), (3, h, w):
    current, 12 propagated neighbours, 3 perturbed, 1 random, then the ground-truth plane."""
    h, w = state_d.shape
    dt = state_d.dtype
    rays_p = _rays_at(K, u.to(dt), v.to(dt))
    lin = v * w + u
    cur_d = state_d.reshape(-1)[lin][None, None]  # 1 1 P
    cur_n = state_n.reshape(3, -1)[:, lin][None, :, None]  # 1 3 1 P
    ds, ns = [cur_d], [cur_n]
    for dx, dy in PROPAGATION_OFFSETS:
        nu, nv = (u + dx).clamp(0, w - 1), (v + dy).clamp(0, h - 1)
        nl = nv * w + nu
        dn = state_d.reshape(-1)[nl][None]
        nn_ = state_n.reshape(3, -1)[:, nl][:, None]
        rn = _rays_at(K, nu.to(dt), nv.to(dt))
        ds.append(propagate_plane_depth(dn, nn_, rn, rays_p)[None])
        ns.append(nn_[None])
    dmin, dmax = depth_range
    span = 1.0 / dmin - 1.0 / dmax
    P = u.shape[0]
    r = torch.rand((2, 1, P), generator=gen, dtype=dt) * 2 - 1
    inv = (1.0 / cur_d[0]) + r * (o.perturbation * span)
    d_pert = 1.0 / inv.clamp(1.0 / dmax, 1.0 / dmin)
    n_pert = perturb_normals(cur_n.expand(2, -1, -1, -1), rays_p, o.perturbation_deg, gen)
    inv_r = 1.0 / dmax + torch.rand((1, 1, P), generator=gen, dtype=dt) * span
    n_rand = random_normals(1, rays_p, generator=gen, max_angle_deg=60.0)
    ds += [d_pert[0:1], cur_d, d_pert[1:2], 1.0 / inv_r]
    ns += [cur_n, n_pert[0:1], n_pert[1:2], n_rand]
    ds.append(gt_d[None, None])
    ns.append(gt_n[None, :, None])
    cd = torch.cat(ds).clamp(dmin, dmax)
    cd[-1] = gt_d[None]
    return cd, torch.cat(ns)


def _state(gt_d: Tensor, gt_n: Tensor, K: Tensor, depth_range, o: PretrainOptions, gen: torch.Generator):
    """Simulated mid-PatchMatch state (h, w), (3, h, w): the ground truth with per-sample noise in
    inverse depth and normal, some pixels random (and random where there is no ground truth)."""
    h, w = gt_d.shape
    rays = pixel_rays(K.to(gt_d.dtype), h, w)
    dmin, dmax = depth_range
    span = 1.0 / dmin - 1.0 / dmax
    lo, hi = np.log(o.state_noise[0]), np.log(o.state_noise[1])
    a = float(np.exp(lo + (hi - lo) * torch.rand((), generator=gen).item()))
    valid = gt_d > 0
    inv = 1.0 / gt_d.clamp_min(1e-6) + torch.randn((h, w), generator=gen) * (a * span)
    d = 1.0 / inv.clamp(1.0 / dmax, 1.0 / dmin)
    n = perturb_normals(torch.where(valid[None], gt_n, -rays / rays.norm(dim=0, keepdim=True))[None], rays,
                        o.state_normal_deg * float(torch.rand((), generator=gen)), gen)[0]
    rnd = (torch.rand((h, w), generator=gen) < o.state_random_fraction) | ~valid
    d_r = 1.0 / (1.0 / dmax + torch.rand((h, w), generator=gen) * span)
    n_r = random_normals(1, rays, generator=gen, max_angle_deg=60.0)[0]
    d = torch.where(rnd, d_r, d)
    n = torch.where(rnd[None], n_r, n)
    return d, face_camera(n, rays)


def _current_plane_visibility(model: PatchflowModel, corr: Tensor, cand_d: Tensor, cand_n: Tensor,
                              rays_p: Tensor, src_T_ref: Tensor, k: int) -> Tensor:
    """View weights (S, P) at the current plane (candidate 0) of the P pixels with rays rays_p
    (3, P), as the engine selects them: the k highest view logits, softmax over those."""
    X_cur = cand_d[0, 0][None] * rays_p
    pri_cur = pixel_priors(X_cur, cand_n[0, :, 0], src_T_ref)
    logits = model.view_logits(corr[:, 0], pri_cur)  # S x P
    sel = torch.topk(logits.detach(), k, dim=0).indices
    mask = torch.zeros_like(logits, dtype=torch.bool).scatter(0, sel, True)
    return torch.softmax(torch.where(mask, logits, torch.full_like(logits, -float("inf"))), dim=0)


def _ground_truth_view_loss(model: PatchflowModel, corr: Tensor, pd: Tensor, pn: Tensor, rays_p: Tensor,
                            K_src: Tensor, src_T_ref: Tensor, src_depth: Tensor, src_hw: tuple[int, int],
                            rel_tol: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """View supervision at the ground-truth plane (the last candidate: depth pd (P,), normal pn
    (3, P)): binary cross-entropy of the view logits against the visibility labels, over the
    known labels. Returns (loss, logits (S, P), labels (S, P), known (S, P) as weights)."""
    X_gt = pd[None] * rays_p
    lab, known = visibility_labels(X_gt, K_src, src_T_ref, src_depth, src_hw, rel_tol)
    logit_gt = model.view_logits(corr[:, -1], pixel_priors(X_gt, pn, src_T_ref))
    kn = known.to(logit_gt.dtype)
    l_view = (F.binary_cross_entropy_with_logits(logit_gt, lab, reduction="none") * kn).sum() / kn.sum().clamp_min(1)
    return l_view, logit_gt, lab, kn


def pretrain_loss(model: PatchflowModel, sample: PretrainSample, o: PretrainOptions,
                  gen: torch.Generator) -> tuple[Tensor, dict]:
    """Total supervised loss of one sample and its float parts (per term, summed over scales,
    plus candidate top-1 accuracy and view accuracy at the finest scale)."""
    h0, w0 = sample.ref_image.shape[-2:]
    S, _, Hs, Ws = sample.src_images.shape
    feats_r, cops = _features(model, sample.ref_image[None], True)
    with torch.set_grad_enabled(o.source_gradients and torch.is_grad_enabled()):
        feats_s, _ = _features(model, sample.src_images, False)
    src_T_ref = torch.stack([
        torch.as_tensor(relative_pose(sample.src_T_world[i].double().cpu().numpy(),
                                      sample.ref_T_world.double().cpu().numpy()), dtype=torch.float32)
        for i in range(S)
    ]).to(sample.ref_image.device)
    k = min(o.num_selected_views, S)
    total = sample.ref_image.new_zeros(())
    parts = {"candidate_ce": 0.0, "view_bce": 0.0, "coplanarity": 0.0, "top1": 0.0, "view_acc": 0.0, "pixels": 0}
    for s, scale in enumerate(NETWORK_SCALES):
        ws = o.scale_weights[s]
        if ws <= 0:
            continue
        h, w = scaled_size(h0, w0, scale)
        hs, wsz = scaled_size(Hs, Ws, scale)
        gt_d, gt_n, K_s = ground_truth_at(sample.depth, sample.normal, sample.K_ref, h, w)
        K_src = torch.stack([
            torch.as_tensor(scale_intrinsics(sample.K_src[i].double().cpu().numpy(), wsz / Ws, hs / Hs),
                            dtype=torch.float32) for i in range(S)
        ]).to(K_s.device)
        cop = cops[s][0]
        tgt, val = coplanarity_targets(gt_d, gt_n, K_s, o.support_dilation_px, o.coplanarity_rel_tol)
        l_cop = coplanarity_loss(cop, tgt, val)
        valid = (gt_d > 0) & (gt_n.abs().sum(0) > 0)
        idx = torch.nonzero(valid.reshape(-1)).squeeze(1)
        if idx.numel() < 16:
            total = total + ws * o.weight_coplanarity * l_cop
            parts["coplanarity"] += float(l_cop.detach())
            continue
        if idx.numel() > o.pixels_per_scale:
            pick = torch.randperm(idx.numel(), generator=gen)[: o.pixels_per_scale]
            idx = idx[pick]
        u, v = idx % w, idx // w
        with torch.no_grad():
            st_d, st_n = _state(gt_d, gt_n, K_s, sample.depth_range, o, gen)
            pd, pn = gt_d.reshape(-1)[idx], gt_n.reshape(3, -1)[:, idx]
            cand_d, cand_n = _candidates(st_d, st_n, u, v, K_s, pd, pn, sample.depth_range, o, gen)
            sigma_d = max(o.sigma_depth_rel[s], float(sample.depth_sigma_floor))
            lik = plane_likelihood(cand_d, cand_n, pd[None], pn[:, None], sigma_d,
                                   o.sigma_normal_deg[s])[:, 0]  # N x P
        wts = cop.reshape(9, -1)[:, idx]
        corr = pixel_support_correlation(feats_r[s][0], feats_s[s], u, v, cand_d, cand_n, K_s, K_src, src_T_ref,
                                         wts, model.num_groups, o.support_dilation_px)  # S N P G
        pho = model.photometric_score(corr)  # S N P
        # view selection at the current plane (candidate 0), as the engine does
        rays_p = _rays_at(K_s, u.to(torch.float32), v.to(torch.float32))[:, 0]
        vis = _current_plane_visibility(model, corr, cand_d, cand_n, rays_p, src_T_ref, k)
        score = (vis[:, None] * pho).sum(0)  # N x P
        logp = torch.log_softmax(-score / CANDIDATE_TEMPERATURE, dim=0)
        q = lik / lik.sum(0, keepdim=True).clamp_min(1e-12)
        l_ce = -(q * logp).sum(0).mean()
        # view supervision at the ground-truth plane (last candidate)
        l_view, logit_gt, lab, kn = _ground_truth_view_loss(model, corr, pd, pn, rays_p, K_src, src_T_ref,
                                                            sample.src_depth, (hs, wsz), o.visibility_rel_tol)
        total = total + ws * (o.weight_candidate_ce * l_ce + o.weight_view * l_view + o.weight_coplanarity * l_cop)
        parts["candidate_ce"] += float(l_ce.detach())
        parts["view_bce"] += float(l_view.detach())
        parts["coplanarity"] += float(l_cop.detach())
        with torch.no_grad():
            best = lik.argmax(0)
            top = score[:-1].argmin(0)  # the engine never sees the GT plane: pick among the rest
            parts["top1"] = float((lik[:-1].gather(0, top[None])[0] >= lik[:-1].max(0).values - 1e-6).float().mean())
            parts["view_acc"] = float((((logit_gt > 0).to(lab.dtype) == lab).float() * kn).sum() / kn.sum().clamp_min(1))
            parts["gt_rank1"] = float((score.argmin(0) == best).float().mean())
            parts["pixels"] += int(idx.numel())
    parts["loss"] = float(total.detach())
    return total, parts


def pretrain_step(model: PatchflowModel, optimizer: torch.optim.Optimizer, sample: PretrainSample,
                  o: PretrainOptions, step: int) -> dict:
    """One optimisation step of the supervised stage on one sample (float parts + grad_norm)."""
    model.train()
    gen = torch.Generator()
    gen.manual_seed(int(o.seed) * 1_000_003 + int(step) * 7919 + 5)
    loss, parts = pretrain_loss(model, sample, o, gen)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip)
    optimizer.step()
    parts["grad_norm"] = float(gn)
    return parts


@torch.no_grad()
def pretrain_validate(model: PatchflowModel, samples: list[PretrainSample], o: PretrainOptions) -> dict:
    """Mean loss parts of `samples` with fixed draws (comparable across checkpoints)."""
    model.eval()
    acc: dict = {}
    for i, smp in enumerate(samples):
        gen = torch.Generator()
        gen.manual_seed(987_654 + i)
        _, parts = pretrain_loss(model, smp, o, gen)
        for key, val in parts.items():
            acc.setdefault(key, []).append(val)
    return {key: float(np.mean(v)) for key, v in acc.items()}
