"""Photometric scoring of candidate planes at supporting pixels (plain PyTorch path).

Owns the two supporting-pixel primitives (`support_correlation` for learned features,
`support_ncc` for intensities; `pipeline/kernels/` re-implements both as fused kernels with the
same semantics), the support weights and adaptive sampling, and the conversions of their results
to scores (`learned_score`, `ncc_to_score`). Which implementation a stage calls is chosen in
`pipeline/scorers.py`; this module never imports `pipeline.kernels`. Pure tensor functions,
device-agnostic, memory-bounded by chunking over candidate planes and rows; no I/O.

Warp of a supporting pixel (shared by both primitives and by the fused kernels):
for reference pixel p, candidate plane n (depth d_n(p), unit normal m_n(p), reference frame) and
integer offset o_q = (dx, dy), the supporting pixel q = p + o_q is mapped to source s by the
plane-induced homography H_{s,n,p} = K_s (R_s - t_s m^T / rho) K_ref^-1, rho = -d m . K_ref^-1 p.
Computed equivalently as: r_q = K_ref^-1 [q, 1], d_q = d (m . r_p) / (m . r_q) (depth of the
plane along ray q), x = K_s (d_q R_s r_q + t_s), q' = (x_0 / x_2, x_1 / x_2).
A sample is *valid* iff
- q lies inside the reference image (0 <= u <= W-1, 0 <= v <= H-1, integer),
- d_q > 0 (the plane is hit in front of the reference camera),
- x_2 > MIN_Z (in front of the source camera; MIN_Z from `pipeline.geometry`),
- q' lies inside the source image: 0 <= u' <= Ws-1 and 0 <= v' <= Hs-1 (continuous).
Source values are bilinear in q' (pixel centres at integers, (0, 0) top-left); invalid samples
contribute 0.
"""
from __future__ import annotations

from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor

from .checks import check_shape, check_support_args
from .geometry import MIN_Z, NCC_INVALID, NCC_MIN_VAR, NCC_MIN_WEIGHT_FRACTION, pixel_rays, support_depths

#: per-chunk budget of S x C x N_chunk x rows x W elements of one supporting-pixel sample
CHUNK_ELEMENTS = 1 << 20


def support_offsets(dilation: int, radius: int = 1, device=None) -> Tensor:
    """Offsets (Q, 2) int64 (dx, dy) of the (2 radius + 1)^2 supporting pixels, row-major
    (dy outer, dx inner), times `dilation`; radius 1 gives the paper's 3x3 pattern, centre at 4."""
    r = torch.arange(-radius, radius + 1, device=device, dtype=torch.int64) * dilation
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=1)


def _shift(x: Tensor, dx: int, dy: int, y0: int, y1: int) -> Tensor:
    """x (..., H, W) sampled at rows y0..y1-1 shifted by (dx, dy): out[.., y, u] = x[.., y+dy, u+dx],
    zero outside the image. Returns (..., y1 - y0, W)."""
    H, W = x.shape[-2:]
    out = x.new_zeros(*x.shape[:-2], y1 - y0, W)
    ys, ye = max(y0 + dy, 0), min(y1 + dy, H)
    xs, xe = max(dx, 0), min(W + dx, W)
    if ys >= ye or xs >= xe:
        return out
    out[..., ys - dy - y0 : ye - dy - y0, xs - dx : xe - dx] = x[..., ys:ye, xs:xe]
    return out


def _inside_mask(H: int, W: int, dx: int, dy: int, y0: int, y1: int, device) -> Tensor:
    """(rows, W) bool: p + (dx, dy) inside the reference image for rows y0..y1-1."""
    v = torch.arange(y0, y1, device=device) + dy
    u = torch.arange(W, device=device) + dx
    return ((v >= 0) & (v < H))[:, None] & ((u >= 0) & (u < W))[None, :]


def iter_support_samples(
    ref: Tensor,
    src: Tensor,
    depth: Tensor,
    normal: Tensor,
    K_ref: Tensor,
    K_src: Tensor,
    src_T_ref: Tensor,
    offsets: Tensor,
    chunk_elements: int = CHUNK_ELEMENTS,
) -> Iterator[tuple[int, int, int, int, list[tuple[int, Tensor, Tensor, Tensor]]]]:
    """Chunked warp of all supporting samples (see the module docstring for the warp).

    ref (C, H, W); src (S, C, Hs, Ws); depth (N, H, W); normal (N, 3, H, W); K_ref (3, 3);
    K_src (S, 3, 3); src_T_ref (S, 4, 4); offsets (Q, 2) int64.
    Yields (y0, y1, n0, n1, samples) per chunk of rows [y0, y1) and candidates [n0, n1); samples is
    a list over q of (q, ref_q (C, rows, W) zero outside, src_q (S, C, n, rows, W) bilinear,
    valid (S, n, rows, W) float 0/1 including the reference-inside test).
    """
    C, H, W = ref.shape
    S, _, Hs, Ws = src.shape
    N = depth.shape[0]
    dt = ref.dtype
    rays = pixel_rays(K_ref.to(dt), H, W)  # 3 x H x W
    Kinv = torch.linalg.inv(K_ref.to(dt))
    R = src_T_ref[:, :3, :3].to(dt)
    t = src_T_ref[:, :3, 3].to(dt)
    KR = K_src.to(dt) @ R  # S x 3 x 3
    Kt = (K_src.to(dt) @ t.unsqueeze(-1)).squeeze(-1)  # S x 3
    per_row = max(1, S * C * W)
    rows = max(1, min(H, chunk_elements // per_row))
    n_chunk = max(1, min(N, chunk_elements // (per_row * rows)))
    off = [(int(a), int(b)) for a, b in offsets.tolist()]
    sx = 2.0 / max(Ws - 1, 1)
    sy = 2.0 / max(Hs - 1, 1)
    for y0 in range(0, H, rows):
        y1 = min(H, y0 + rows)
        h = y1 - y0
        rays_p = rays[:, y0:y1]
        for n0 in range(0, N, n_chunk):
            n1 = min(N, n0 + n_chunk)
            n = n1 - n0
            d = depth[n0:n1, y0:y1]
            m = normal[n0:n1, :, y0:y1]
            samples = []
            for q, (dx, dy) in enumerate(off):
                ref_q = _shift(ref, dx, dy, y0, y1)
                inside_r = _inside_mask(H, W, dx, dy, y0, y1, ref.device)
                rays_q = rays_p + (Kinv[:, 0] * dx + Kinv[:, 1] * dy)[:, None, None]
                d_q = support_depths(d, m, rays_p, rays_q)  # n x h x W
                proj = torch.einsum("sij,jhw->sihw", KR, rays_q)  # S x 3 x h x W
                dq = d_q[None]  # 1 x n x h x W
                z = torch.addcmul(Kt[:, 2, None, None, None], dq, proj[:, None, 2])  # S x n x h x W
                zc = z.clamp_min(MIN_Z)
                u = torch.addcmul(Kt[:, 0, None, None, None], dq, proj[:, None, 0]).div_(zc)
                v = torch.addcmul(Kt[:, 1, None, None, None], dq, proj[:, None, 1]).div_(zc)
                valid = (z > MIN_Z) & (d_q > 0)[None] & inside_r[None, None]
                valid &= (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
                if u.requires_grad:
                    grid = torch.stack([u * sx - 1.0, v * sy - 1.0], dim=-1)
                else:
                    grid = torch.empty(S, n, h, W, 2, dtype=dt, device=ref.device)
                    torch.mul(u, sx, out=grid[..., 0]).sub_(1.0)
                    torch.mul(v, sy, out=grid[..., 1]).sub_(1.0)
                grid = grid.reshape(S, n * h, W, 2)
                src_q = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)
                samples.append((q, ref_q, src_q.reshape(S, C, n, h, W), valid.to(dt)))
            yield y0, y1, n0, n1, samples


def support_correlation(
    ref_feat: Tensor,
    src_feat: Tensor,
    depth: Tensor,
    normal: Tensor,
    K_ref: Tensor,
    K_src: Tensor,
    src_T_ref: Tensor,
    offsets: Tensor,
    weights: Tensor,
    groups: int,
    chunk_elements: int = CHUNK_ELEMENTS,
    slots: Tensor | None = None,
) -> Tensor:
    """Supporting-pixel-weighted group-wise correlation of every candidate plane and source view.

    ref_feat: (C, H, W) reference features; src_feat: (S, C, Hs, Ws) source features;
    depth: (N, H, W) candidate depths (reference z, scene units); normal: (N, 3, H, W) candidate
    unit normals (reference frame); K_ref: (3, 3) at (H, W); K_src: (S, 3, 3) at (Hs, Ws);
    src_T_ref: (S, 4, 4); offsets: (Q, 2) int64 (dx, dy) reference-pixel offsets (dilation
    applied); weights: (Q, H, W) support weight of sample q at pixel p; groups: G, C % G == 0.

    Returns (S, N, G, H, W):
        out[s, n, g, p] = sum_q weights[q, p] * valid * mean_{c in group g}
                          ref_feat[c, p + o_q] * bilinear(src_feat[s, c], H_{s,n,p}(p + o_q))
    with channels grouped contiguously (group g = channels g*C/G .. (g+1)*C/G - 1) and `valid` as
    in the module docstring. Differentiable w.r.t. ref_feat, src_feat, weights (and depth/normal
    through the bilinear coordinates).
    slots: optional compact supports (J, H, W) indices into offsets, weights then (J, H, W)
    (`adaptive_support_slots`); the same as their `dense_weights`.
    """
    if slots is not None:
        weights = dense_weights(slots, weights, offsets.shape[0])
    check_support_args(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, weights)
    C, H, W = ref_feat.shape
    S = src_feat.shape[0]
    N = depth.shape[0]
    if C % groups != 0:
        raise ValueError(f"channels {C} not divisible by groups {groups}")
    cg = C // groups
    w_all = weights.to(ref_feat.dtype)
    row_parts = []
    cur_rows: list[Tensor] = []
    last_y0 = None
    for y0, y1, n0, n1, samples in iter_support_samples(
        ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, chunk_elements
    ):
        if last_y0 is not None and y0 != last_y0:
            row_parts.append(torch.cat(cur_rows, dim=1))
            cur_rows = []
        last_y0 = y0
        acc = None
        for q, ref_q, src_q, valid in samples:
            n, h = src_q.shape[2], src_q.shape[3]
            prod = (src_q * ref_q[None, :, None]).reshape(S, groups, cg, n, h, W).mean(dim=2)
            term = prod * (valid * w_all[q, y0:y1])[:, None]  # S x G x n x h x W
            acc = term if acc is None else acc + term
        cur_rows.append(acc.permute(0, 2, 1, 3, 4))  # S x n x G x h x W
    row_parts.append(torch.cat(cur_rows, dim=1))
    out = torch.cat(row_parts, dim=3)
    assert out.shape == (S, N, groups, H, W)
    return out


def support_ncc(
    ref_img: Tensor,
    src_img: Tensor,
    depth: Tensor,
    normal: Tensor,
    K_ref: Tensor,
    K_src: Tensor,
    src_T_ref: Tensor,
    offsets: Tensor,
    weights: Tensor,
    chunk_elements: int = CHUNK_ELEMENTS,
    slots: Tensor | None = None,
) -> Tensor:
    """Weighted normalised cross-correlation over the supporting samples of each candidate plane.

    ref_img: (1, H, W) reference intensity in [0, 1]; src_img: (S, 1, Hs, Ws); depth (N, H, W);
    normal (N, 3, H, W); K_ref, K_src, src_T_ref, offsets (Q, 2), weights (Q, H, W) >= 0 as in
    `support_correlation`.

    With x_q = ref_img(p + o_q), y_q = bilinear source sample, a_q = weights[q, p] * valid_q
    (validity as in the module docstring), A = sum_q a_q and weighted moments
    mx = sum a x / A, my = sum a y / A, vx = sum a x^2 / A - mx^2, vy = sum a y^2 / A - my^2,
    cxy = sum a x y / A - mx my:
        ncc = clamp(cxy / sqrt(vx vy), -1, 1)
    and ncc = NCC_INVALID (-1) where A < NCC_MIN_WEIGHT_FRACTION * sum_q weights[q, p] or
    A <= 0 or vx < NCC_MIN_VAR or vy < NCC_MIN_VAR.
    slots: optional compact supports (J, H, W) indices into offsets, weights then (J, H, W)
    (`adaptive_support_slots`); the same as their `dense_weights`.
    Returns (S, N, H, W).
    """
    if slots is not None:
        weights = dense_weights(slots, weights, offsets.shape[0])
    check_shape(ref_img, ["1", "H", "W"], "ref_img")
    check_support_args(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights)
    _, H, W = ref_img.shape
    S = src_img.shape[0]
    N = depth.shape[0]
    w_all = weights.to(ref_img.dtype)
    total = w_all.sum(dim=0)  # H x W
    out = ref_img.new_empty(S, N, H, W)
    for y0, y1, n0, n1, samples in iter_support_samples(
        ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, chunk_elements
    ):
        sa = sx = sy = sxx = syy = sxy = 0
        for q, ref_q, src_q, valid in samples:
            a = valid * w_all[q, y0:y1]  # S x n x h x W
            x = ref_q[0][None, None]
            y = src_q[:, 0]
            ax = a * x
            ay = a * y
            sa = sa + a
            sx = sx + ax
            sy = sy + ay
            sxx = sxx + ax * x
            syy = syy + ay * y
            sxy = sxy + ax * y
        A = sa.clamp_min(1e-12)
        mx, my = sx / A, sy / A
        vx = sxx / A - mx * mx
        vy = syy / A - my * my
        cxy = sxy / A - mx * my
        ncc = (cxy / torch.sqrt((vx * vy).clamp_min(1e-20))).clamp(-1.0, 1.0)
        ok = (
            (sa >= NCC_MIN_WEIGHT_FRACTION * total[y0:y1])
            & (sa > 0)
            & (vx >= NCC_MIN_VAR)
            & (vy >= NCC_MIN_VAR)
        )
        out[:, n0:n1, y0:y1] = torch.where(ok, ncc, torch.full_like(ncc, NCC_INVALID))
    return out


# --------------------------------------------------------------------------------------------
# Scorers built on the primitives
# --------------------------------------------------------------------------------------------


def bilateral_weights(ref_img: Tensor, offsets: Tensor, sigma_color: float, sigma_spatial_px: float) -> Tensor:
    """Bilateral support weights (Q, H, W) of the ncc scorer.

    ref_img: (1, H, W) intensity in [0, 1]; offsets: (Q, 2) int64. w_q(p) =
    exp(-(I(p + o_q) - I(p))^2 / (2 sigma_color^2) - |o_q|^2 / (2 sigma_spatial_px^2)), 0 where p + o_q
    is outside the image.
    """
    _, H, W = ref_img.shape
    out = []
    for dx, dy in offsets.tolist():
        shifted = _shift(ref_img[0], int(dx), int(dy), 0, H)
        inside = _inside_mask(H, W, int(dx), int(dy), 0, H, ref_img.device).to(ref_img.dtype)
        dc = (shifted - ref_img[0]) ** 2
        w = torch.exp(-dc / (2 * sigma_color**2) - (dx * dx + dy * dy) / (2 * sigma_spatial_px**2))
        out.append(w * inside)
    return torch.stack(out, dim=0)


def sample_support_mask(
    weights: Tensor, k: int, generator: torch.Generator | None = None, centre: int = 4
) -> Tensor:
    """Adaptive supporting-pixel sampling (paper Sec. 3.3): keep the centre and draw k of the other
    Q - 1 supports per pixel without replacement, with probability proportional to `weights`.

    weights: (Q, H, W) >= 0 (coplanarity or bilateral). Returns a (Q, H, W) 0/1 mask of the same
    dtype; k >= Q - 1 keeps everything. Uses Gumbel top-k on log-weights (ties: tiny epsilon).
    """
    drawn = adaptive_support_slots(weights, k, generator, centre)
    if drawn is None:
        return torch.ones_like(weights)
    return torch.zeros_like(weights).scatter_(0, drawn[0], 1.0)


def adaptive_support_slots(
    weights: Tensor, k: int, generator: torch.Generator | None = None, centre: int = 4
) -> tuple[Tensor, Tensor] | None:
    """Adaptive sampling as compact supports: (slots (k+1, H, W) int64 indices of the centre and
    the k drawn supports per pixel (Gumbel top-k on log-weights, without replacement, with
    probability proportional to `weights`), their weights (k+1, H, W)
    rescaled per pixel to the sum of all Q weights), or None when k >= Q - 1 (keep all).

    The learned scorer's aggregated correlation is a weighted sum (not a weighted mean), so
    without the rescale a k-of-8 draw would shrink it by about (k + 1) / 9 and shift the MLP's
    input away from what training showed it (training rescales the same way). Weighted NCC
    is invariant to the rescale.
    """
    Q = weights.shape[0]
    if k >= Q - 1:
        return None
    logw = torch.log(weights.detach().clamp_min(1e-12))
    u = torch.rand(weights.shape, generator=generator, device=weights.device, dtype=weights.dtype)
    g = logw - torch.log(-torch.log(u.clamp(1e-12, 1 - 1e-7)))
    g[centre] = float("inf")
    slots = torch.topk(g, k + 1, dim=0).indices
    kept = weights.gather(0, slots)
    kept = kept * (weights.sum(0, keepdim=True) / kept.sum(0, keepdim=True).clamp_min(1e-6))
    return slots, kept


def dense_weights(slots: Tensor, weights: Tensor, num_offsets: int) -> Tensor:
    """Compact supports (slots (J, H, W), weights (J, H, W)) as dense (Q, H, W) weights, zero at
    the supports not drawn (what the plain scorers take)."""
    out = weights.new_zeros((num_offsets, *weights.shape[1:]))
    return out.scatter(0, slots, weights)


def ncc_to_score(ncc: Tensor, score_max: float) -> Tensor:
    """Photometric log-disbelief of the ncc scorer: (1 - ncc) / 2 * S_max, in [0, S_max]."""
    return (1.0 - ncc) * (0.5 * score_max)


def learned_score(model, corr: Tensor) -> Tensor:
    """Photometric log-disbelief (S, N, H, W) of correlations corr (S, N, G, H, W) via
    `model.photometric_score` (..., G) -> (...) in [0, S_max]."""
    return model.photometric_score(corr.permute(0, 1, 3, 4, 2))


__all__ = [
    "support_offsets",
    "support_correlation",
    "support_ncc",
    "bilateral_weights",
    "adaptive_support_slots",
    "dense_weights",
    "sample_support_mask",
    "ncc_to_score",
    "learned_score",
    "iter_support_samples",
    "CHUNK_ELEMENTS",
]

