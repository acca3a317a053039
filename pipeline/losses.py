"""Training losses of the learned PatchMatch (paper Sec. 3.1-3.2): rewards, REINFORCE, candidate
cross-entropy, and coplanarity supervision derived from ground-truth depth and normals.

Pure tensor functions, no I/O and no model state; `pipeline/train.py` combines them.
Depth errors are relative (|d - D*| / D*) so one sigma works for any scene scale.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from patchflow.pipeline.geometry import backproject, pixel_rays, support_depths

SUPPORT_OFFSETS: tuple[tuple[int, int], ...] = tuple((dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1))
"""(row, column) unit offsets of the 3x3 supporting pattern, row-major, centre at index 4."""


def plane_likelihood(
    depth: Tensor,
    normal: Tensor,
    gt_depth: Tensor,
    gt_normal: Tensor,
    sigma_depth_rel: float,
    sigma_normal_deg: float,
) -> Tensor:
    """Unnormalised Gaussian likelihood N(d; D*, sigma_d) * N(n; N*, sigma_n) in [0, 1].

    depth: (..., H, W) scene units; normal: (..., 3, H, W) unit, reference frame;
    gt_depth: (H, W) or broadcastable, 0 = invalid; gt_normal: (3, H, W) or broadcastable.
    sigma_depth_rel: sigma of the relative depth error; sigma_normal_deg: sigma of the normal
    angle, degrees. Returns (..., H, W); 0 where the ground truth is invalid.
    """
    valid = gt_depth > 0
    rel = (depth - gt_depth) / gt_depth.clamp_min(1e-12)
    cos = (normal * gt_normal).sum(dim=-3).clamp(-1.0, 1.0)
    ang = torch.rad2deg(torch.acos(cos * (1 - 1e-7)))
    lik = torch.exp(-0.5 * (rel / sigma_depth_rel) ** 2 - 0.5 * (ang / sigma_normal_deg) ** 2)
    return torch.where(valid, lik, torch.zeros_like(lik))


def discounted_returns(rewards: Tensor, gamma: float) -> Tensor:
    """Returns R_t = sum_{t' >= t} gamma^(t' - t) r_t' along dim 0.

    rewards: (T, ...) per-iteration rewards. Returns (T, ...).
    """
    out = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def reinforce_loss(log_probs: Tensor, rewards: Tensor, gamma: float, mask: Tensor | None = None) -> Tensor:
    """REINFORCE surrogate -sum_t (R_t - b_t) log pi_t, averaged over pixels (paper Eq. 3).

    log_probs: (T, ...) log-probabilities of the actions taken at each iteration (view and/or
    candidate choices, summed); rewards: (T, ...) reward after each iteration (no gradient);
    mask: (...) bool valid pixels or None. b_t is the mean return of iteration t over valid
    pixels (a variance-reducing baseline that keeps the gradient unbiased in expectation).
    Returns a scalar.
    """
    with torch.no_grad():
        R = discounted_returns(rewards.detach(), gamma)
        if mask is None:
            m = torch.ones_like(R[0], dtype=torch.bool)
        else:
            m = mask.expand_as(R[0])
        mf = m.to(R.dtype)
        denom = mf.sum().clamp_min(1.0)
        base = (R * mf).flatten(1).sum(1) / denom  # T
        adv = (R - base.view(-1, *([1] * (R.dim() - 1)))) * mf
    return -(adv * log_probs).flatten(1).sum(1).sum() / denom


def candidate_cross_entropy(scores: Tensor, target_lik: Tensor, dim: int = 0, min_mass: float = 1e-3) -> Tensor:
    """Cross-entropy between the ground-truth candidate distribution and softmax(-scores).

    scores: (..., K, ...) candidate log-disbeliefs (lower = better) with the K candidates on
    `dim`; target_lik: same shape, ground-truth likelihoods (`plane_likelihood`) of each
    candidate. Pixels whose candidates all have total likelihood below `min_mass` carry no
    target and are left out. Returns a scalar (mean over the remaining pixels, 0 if none).
    """
    logp = torch.log_softmax(-scores, dim=dim)
    mass = target_lik.sum(dim=dim, keepdim=True)
    keep = (mass > min_mass).squeeze(dim)
    q = target_lik / mass.clamp_min(1e-12)
    ce = -(q.detach() * logp).sum(dim=dim)
    n = keep.sum()
    if n == 0:
        return scores.sum() * 0.0
    return ce[keep].sum() / n


def coplanarity_targets(
    gt_depth: Tensor, gt_normal: Tensor, K: Tensor, dilation: int = 3, rel_tol: float = 0.01
) -> tuple[Tensor, Tensor]:
    """Ground-truth coplanarity of the 3x3 dilated supports from depth and normals.

    For pixel p with plane (D*(p), N*(p)) and supporting pixel q = p + dilation * o, the target
    is exp(-0.5 (e / rel_tol)^2) with e = |d_plane(q) - D*(q)| / D*(q), d_plane(q) the depth at
    q's ray of p's tangent plane: 1 when q's 3D point lies on p's plane, ~0 across a depth
    discontinuity or a crease. The centre is 1.

    gt_depth: (B, H, W) or (H, W) float, 0 = invalid; gt_normal: (B, 3, H, W) or (3, H, W), unit,
    camera frame; K: (3, 3) intrinsics at this resolution (shared by the batch).
    Returns (target (B, 9, H, W) in [0, 1], valid (B, 9, H, W) bool): valid needs p and q inside
    the image with valid depth.
    """
    squeeze = gt_depth.dim() == 2
    if squeeze:
        gt_depth, gt_normal = gt_depth[None], gt_normal[None]
    b, h, w = gt_depth.shape
    rays = pixel_rays(K.to(gt_depth.dtype), h, w)  # 3 x H x W
    pad = dilation
    dpad = F.pad(gt_depth[:, None], (pad, pad, pad, pad), value=0.0)[:, 0]
    rpad = F.pad(rays[None], (pad, pad, pad, pad), mode="replicate")[0]
    targets, valids = [], []
    for dv, du in SUPPORT_OFFSETS:
        ys, xs = pad + dv * dilation, pad + du * dilation
        d_q = dpad[:, ys : ys + h, xs : xs + w]
        r_q = rpad[:, ys : ys + h, xs : xs + w]
        inside_v = (torch.arange(h, device=gt_depth.device) + dv * dilation)
        inside_u = (torch.arange(w, device=gt_depth.device) + du * dilation)
        inside = ((inside_v >= 0) & (inside_v < h))[:, None] & ((inside_u >= 0) & (inside_u < w))[None, :]
        d_plane = support_depths(gt_depth, gt_normal, rays, r_q)
        err = (d_plane - d_q).abs() / d_q.clamp_min(1e-12)
        tgt = torch.exp(-0.5 * (err / rel_tol) ** 2)
        tgt = torch.where(d_plane > 0, tgt, torch.zeros_like(tgt))
        val = (gt_depth > 0) & (d_q > 0) & inside[None]
        if dv == 0 and du == 0:
            tgt = torch.ones_like(tgt)
        targets.append(tgt)
        valids.append(val)
    target = torch.stack(targets, 1)
    valid = torch.stack(valids, 1)
    if squeeze:
        return target[0], valid[0]
    return target, valid


def coplanarity_loss(pred: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Masked mean squared error between predicted and ground-truth coplanarity.

    pred, target: (B, 9, H, W) in [0, 1]; valid: (B, 9, H, W) bool. Returns a scalar.
    """
    m = valid.to(pred.dtype)
    return (((pred - target.detach()) ** 2) * m).sum() / m.sum().clamp_min(1.0)


def normals_from_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame unit normals (3, H, W) of a depth map by central differences of its points.

    depth: (H, W) float, 0 = invalid; K: (3, 3) at this resolution. For data sets that ship
    depth but no normals (BlendedMVS). Normals face the camera; pixels whose 4-neighbourhood
    has an invalid depth (or a degenerate cross product) get (0, 0, 0), which makes every
    likelihood and coplanarity target there 0.
    """
    X = backproject(depth, K)  # 3 x H x W
    valid = depth > 0
    Xp = F.pad(X[None], (1, 1, 1, 1), mode="replicate")[0]
    vp = F.pad(valid[None, None].float(), (1, 1, 1, 1), value=0.0)[0, 0] > 0
    du = Xp[:, 1:-1, 2:] - Xp[:, 1:-1, :-2]
    dv = Xp[:, 2:, 1:-1] - Xp[:, :-2, 1:-1]
    ok = valid & vp[1:-1, 2:] & vp[1:-1, :-2] & vp[2:, 1:-1] & vp[:-2, 1:-1]
    n = torch.linalg.cross(du, dv, dim=0)
    norm = torch.linalg.vector_norm(n, dim=0, keepdim=True)
    ok = ok & (norm[0] > 1e-12)
    n = n / norm.clamp_min(1e-12)
    flip = (n * X).sum(0, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    return n * ok[None].to(n.dtype)
