"""CUDA fused kernels in Triton: `support_correlation` and `support_ncc` with the plain path's
semantics (`pipeline/scoring.py`, warp and masks in its module docstring).

Owns the Triton programs and their wrappers; importing this module never fails: without
`triton` (or without CUDA) `unavailable_reason()` says why and the engine uses the plain path.
One program handles BLOCK_P pixels of one (source, candidate) pair and loops over the supporting
pixels, so memory is the output plus the channel-last copies of the features. Forward only.
With TRITON_INTERPRET=1 (set before the first import of triton) the kernels also run on CPU
tensors, which is how they are checked on machines without a GPU.
"""
from __future__ import annotations

import os

import torch
from torch import Tensor

from patchflow.pipeline.geometry import MIN_Z, NCC_INVALID, NCC_MIN_VAR, NCC_MIN_WEIGHT_FRACTION

from patchflow.pipeline.checks import check_support_args

from .cpu import check_no_grad, check_groups, check_images, source_geometry

try:  # optional dependency
    import triton
    import triton.language as tl

    _import_error: str | None = None
except Exception as exc:  # noqa: BLE001 - any import problem means "not available"
    triton = None
    tl = None
    _import_error = f"triton not importable ({type(exc).__name__}: {exc})"


def _interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "") == "1"


def unavailable_reason() -> str | None:
    """None when the Triton kernels can run on CUDA tensors, else why not."""
    if _import_error is not None:
        return _import_error
    if not torch.cuda.is_available() and not _interpreting():
        return "CUDA is not available"
    return None


if triton is not None:

    @triton.jit
    def _plane(depth_ptr, normal_ptr, kinv_ptr, n, pix, HW, uf, vf, mask_p):
        """Per-pixel plane terms: (d (m . r_p), m . r_p, m . K^-1 col 0, m . K^-1 col 1)."""
        d = tl.load(depth_ptr + n * HW + pix, mask=mask_p, other=1.0)
        nbase = normal_ptr + n * 3 * HW + pix
        nx = tl.load(nbase, mask=mask_p, other=0.0)
        ny = tl.load(nbase + HW, mask=mask_p, other=0.0)
        nz = tl.load(nbase + 2 * HW, mask=mask_p, other=-1.0)
        k0 = tl.load(kinv_ptr + 0)
        k1 = tl.load(kinv_ptr + 1)
        k2 = tl.load(kinv_ptr + 2)
        k3 = tl.load(kinv_ptr + 3)
        k4 = tl.load(kinv_ptr + 4)
        k5 = tl.load(kinv_ptr + 5)
        k6 = tl.load(kinv_ptr + 6)
        k7 = tl.load(kinv_ptr + 7)
        k8 = tl.load(kinv_ptr + 8)
        rx = k0 * uf + k1 * vf + k2
        ry = k3 * uf + k4 * vf + k5
        rz = k6 * uf + k7 * vf + k8
        mp = nx * rx + ny * ry + nz * rz
        m0 = nx * k0 + ny * k3 + nz * k6
        m1 = nx * k1 + ny * k4 + nz * k7
        return d * mp, mp, m0, m1

    @triton.jit
    def _warp(geo_ptr, s, dnum, mp, m0, m1, qxf, qyf, dxf, dyf, Hs, Ws, min_z):
        """Source coordinates (x, y) of supporting pixel q and its geometric validity."""
        g = geo_ptr + s * 12
        a0 = tl.load(g + 0)
        a1 = tl.load(g + 1)
        a2 = tl.load(g + 2)
        a3 = tl.load(g + 3)
        a4 = tl.load(g + 4)
        a5 = tl.load(g + 5)
        a6 = tl.load(g + 6)
        a7 = tl.load(g + 7)
        a8 = tl.load(g + 8)
        b0 = tl.load(g + 9)
        b1 = tl.load(g + 10)
        b2 = tl.load(g + 11)
        den = mp + m0 * dxf + m1 * dyf
        den = tl.where(tl.abs(den) < 1e-8, -1e-8, den)
        dq = dnum / den
        z = dq * (a6 * qxf + a7 * qyf + a8) + b2
        zc = tl.where(z > min_z, z, 1.0)
        x = (dq * (a0 * qxf + a1 * qyf + a2) + b0) / zc
        y = (dq * (a3 * qxf + a4 * qyf + a5) + b1) / zc
        ok = (dq > 0) & (z > min_z) & (x >= 0) & (x <= Ws - 1) & (y >= 0) & (y <= Hs - 1)
        return x, y, ok

    @triton.jit
    def _footprint(x, y, ok, Hs, Ws):
        """Bilinear corner indices (flat pixel indices, border-clamped) and weights."""
        xs = tl.where(ok, x, 0.0)
        ys = tl.where(ok, y, 0.0)
        x0f = tl.floor(xs)
        y0f = tl.floor(ys)
        fx = xs - x0f
        fy = ys - y0f
        x0 = x0f.to(tl.int32)
        y0 = y0f.to(tl.int32)
        x1 = tl.minimum(x0 + 1, Ws - 1)
        y1 = tl.minimum(y0 + 1, Hs - 1)
        i00 = y0 * Ws + x0
        i01 = y0 * Ws + x1
        i10 = y1 * Ws + x0
        i11 = y1 * Ws + x1
        w00 = (1.0 - fx) * (1.0 - fy)
        w01 = fx * (1.0 - fy)
        w10 = (1.0 - fx) * fy
        w11 = fx * fy
        return i00, i01, i10, i11, w00, w01, w10, w11

    @triton.jit
    def _correlation_kernel(
        ref_ptr,  # H x W x C channel-last
        src_ptr,  # S x Hs x Ws x C channel-last
        depth_ptr,  # N x H x W
        normal_ptr,  # N x 3 x H x W
        kinv_ptr,  # 9
        geo_ptr,  # S x 12
        off_ptr,  # Q x 2 int64
        w_ptr,  # Q x H x W
        out_ptr,  # S x N x G x H x W
        N,
        H,
        W,
        Hs,
        Ws,
        C,
        Q,
        G,
        Cg,
        inv_cg,
        min_z,
        BLOCK_P: tl.constexpr,
        GP: tl.constexpr,
        CGP: tl.constexpr,
    ):
        pid_p = tl.program_id(0)
        pid_sn = tl.program_id(1)
        s = pid_sn // N
        n = pid_sn % N
        HW = H * W
        pix = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
        mask_p = pix < HW
        u = pix % W
        v = pix // W
        dnum, mp, m0, m1 = _plane(
            depth_ptr, normal_ptr, kinv_ptr, n, pix, HW, u.to(tl.float32), v.to(tl.float32), mask_p
        )
        cidx = tl.arange(0, GP * CGP)
        gi = cidx // CGP
        ji = cidx % CGP
        chan = gi * Cg + ji
        cmask = (gi < G) & (ji < Cg)
        src_s = src_ptr + s.to(tl.int64) * Hs * Ws * C
        acc = tl.zeros((BLOCK_P, GP * CGP), dtype=tl.float32)
        for q in range(Q):
            dx = tl.load(off_ptr + 2 * q).to(tl.int32)
            dy = tl.load(off_ptr + 2 * q + 1).to(tl.int32)
            wq = tl.load(w_ptr + q * HW + pix, mask=mask_p, other=0.0)
            qx = u + dx
            qy = v + dy
            inside = mask_p & (qx >= 0) & (qx < W) & (qy >= 0) & (qy < H) & (wq != 0)
            x, y, ok = _warp(
                geo_ptr, s, dnum, mp, m0, m1, qx.to(tl.float32), qy.to(tl.float32),
                dx.to(tl.float32), dy.to(tl.float32), Hs, Ws, min_z,
            )
            ok = ok & inside
            i00, i01, i10, i11, w00, w01, w10, w11 = _footprint(x, y, ok, Hs, Ws)
            m2 = ok[:, None] & cmask[None, :]
            c2 = chan[None, :]
            rq = tl.where(inside, qy * W + qx, 0)
            r = tl.load(ref_ptr + rq[:, None] * C + c2, mask=m2, other=0.0)
            p00 = tl.load(src_s + i00[:, None] * C + c2, mask=m2, other=0.0)
            p01 = tl.load(src_s + i01[:, None] * C + c2, mask=m2, other=0.0)
            p10 = tl.load(src_s + i10[:, None] * C + c2, mask=m2, other=0.0)
            p11 = tl.load(src_s + i11[:, None] * C + c2, mask=m2, other=0.0)
            val = w00[:, None] * p00 + w01[:, None] * p01 + w10[:, None] * p10 + w11[:, None] * p11
            a = tl.where(ok, wq, 0.0)
            acc += a[:, None] * (r * val)
        grp = tl.sum(tl.reshape(acc, (BLOCK_P, GP, CGP)), axis=2) * inv_cg  # BLOCK_P x GP
        g_idx = tl.arange(0, GP)
        obase = out_ptr + (s * N + n).to(tl.int64) * G * HW
        optr = obase + g_idx[None, :] * HW + pix[:, None]
        tl.store(optr, grp, mask=mask_p[:, None] & (g_idx[None, :] < G))

    @triton.jit
    def _ncc_kernel(
        ref_ptr,  # H x W
        src_ptr,  # S x Hs x Ws
        depth_ptr,
        normal_ptr,
        kinv_ptr,
        geo_ptr,
        off_ptr,
        w_ptr,
        total_ptr,  # H x W: sum_q weights
        out_ptr,  # S x N x H x W
        N,
        H,
        W,
        Hs,
        Ws,
        Q,
        min_z,
        min_var,
        min_weight_fraction,
        invalid,
        BLOCK_P: tl.constexpr,
    ):
        pid_p = tl.program_id(0)
        pid_sn = tl.program_id(1)
        s = pid_sn // N
        n = pid_sn % N
        HW = H * W
        pix = pid_p * BLOCK_P + tl.arange(0, BLOCK_P)
        mask_p = pix < HW
        u = pix % W
        v = pix // W
        dnum, mp, m0, m1 = _plane(
            depth_ptr, normal_ptr, kinv_ptr, n, pix, HW, u.to(tl.float32), v.to(tl.float32), mask_p
        )
        src_s = src_ptr + s.to(tl.int64) * Hs * Ws
        # moments in float64: the single-pass variance cancels badly in float32 for flat patches
        sa = tl.zeros((BLOCK_P,), dtype=tl.float64)
        sx = tl.zeros((BLOCK_P,), dtype=tl.float64)
        sy = tl.zeros((BLOCK_P,), dtype=tl.float64)
        sxx = tl.zeros((BLOCK_P,), dtype=tl.float64)
        syy = tl.zeros((BLOCK_P,), dtype=tl.float64)
        sxy = tl.zeros((BLOCK_P,), dtype=tl.float64)
        for q in range(Q):
            dx = tl.load(off_ptr + 2 * q).to(tl.int32)
            dy = tl.load(off_ptr + 2 * q + 1).to(tl.int32)
            wq = tl.load(w_ptr + q * HW + pix, mask=mask_p, other=0.0)
            qx = u + dx
            qy = v + dy
            inside = mask_p & (qx >= 0) & (qx < W) & (qy >= 0) & (qy < H) & (wq != 0)
            x, y, ok = _warp(
                geo_ptr, s, dnum, mp, m0, m1, qx.to(tl.float32), qy.to(tl.float32),
                dx.to(tl.float32), dy.to(tl.float32), Hs, Ws, min_z,
            )
            ok = ok & inside
            i00, i01, i10, i11, w00, w01, w10, w11 = _footprint(x, y, ok, Hs, Ws)
            rq = tl.where(inside, qy * W + qx, 0)
            xv = tl.load(ref_ptr + rq, mask=ok, other=0.0)
            yv = (
                w00 * tl.load(src_s + i00, mask=ok, other=0.0)
                + w01 * tl.load(src_s + i01, mask=ok, other=0.0)
                + w10 * tl.load(src_s + i10, mask=ok, other=0.0)
                + w11 * tl.load(src_s + i11, mask=ok, other=0.0)
            )
            a = tl.where(ok, wq, 0.0).to(tl.float64)
            xv = xv.to(tl.float64)
            yv = yv.to(tl.float64)
            ax = a * xv
            ay = a * yv
            sa += a
            sx += ax
            sy += ay
            sxx += ax * xv
            syy += ay * yv
            sxy += ax * yv
        A = tl.maximum(sa, 1e-12)
        mx = sx / A
        my = sy / A
        vx = sxx / A - mx * mx
        vy = syy / A - my * my
        cxy = sxy / A - mx * my
        ncc = cxy / tl.sqrt(tl.maximum(vx * vy, 1e-20))
        ncc = tl.minimum(tl.maximum(ncc, -1.0), 1.0)
        total = tl.load(total_ptr + pix, mask=mask_p, other=0.0).to(tl.float64)
        ok = (sa >= min_weight_fraction * total) & (sa > 0) & (vx >= min_var) & (vy >= min_var)
        res = tl.where(ok, ncc, invalid).to(tl.float32)
        tl.store(out_ptr + (s * N + n).to(tl.int64) * HW + pix, res, mask=mask_p)


def _next_pow2(x: int) -> int:
    return 1 << max(0, (int(x) - 1).bit_length())


def _require():
    reason = unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"Triton kernels unavailable: {reason}")


def support_correlation(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, groups):
    """Triton `pipeline.scoring.support_correlation` for CUDA tensors (same arguments and result
    (S, N, G, H, W); computed and returned in float32). Forward only."""
    _require()
    check_no_grad(ref_feat, src_feat, depth, normal, weights)
    check_support_args(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, weights)
    c, h, w, G = check_groups(ref_feat, groups)
    S, _, hs, ws = src_feat.shape
    N, Q = depth.shape[0], offsets.shape[0]
    f32 = torch.float32
    dev = ref_feat.device
    kinv, geo = source_geometry(K_ref.to(dev), K_src.to(dev), src_T_ref.to(dev), f32)
    with torch.no_grad():
        ref = ref_feat.detach().to(f32).permute(1, 2, 0).contiguous()
        src = src_feat.detach().to(f32).permute(0, 2, 3, 1).contiguous()
        dep = depth.detach().to(f32).contiguous()
        nrm = normal.detach().to(f32).contiguous()
        off = offsets.detach().to(device=dev, dtype=torch.int64).contiguous()
        wts = weights.detach().to(f32).contiguous()
        out = torch.empty(S, N, G, h, w, device=dev, dtype=f32)
        cg = c // G
        GP, CGP = _next_pow2(G), _next_pow2(cg)
        block_p = max(16, min(128, 4096 // (GP * CGP)))
        grid = (triton.cdiv(h * w, block_p), S * N)
        _correlation_kernel[grid](
            ref, src, dep, nrm, kinv, geo, off, wts, out,
            N, h, w, hs, ws, c, Q, G, cg, 1.0 / cg, MIN_Z,
            BLOCK_P=block_p, GP=GP, CGP=CGP, num_warps=8 if GP * CGP >= 64 else 4,
        )
    return out


def support_ncc(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights):
    """Triton `pipeline.scoring.support_ncc` for CUDA tensors (same arguments, result (S, N, H, W)
    in float32, constants from `pipeline.geometry`). Forward only."""
    _require()
    check_no_grad(ref_img, src_img, depth, normal, weights)
    h, w = check_images(ref_img, src_img)
    S, _, hs, ws = src_img.shape
    check_support_args(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights)
    N, Q = depth.shape[0], offsets.shape[0]
    f32 = torch.float32
    dev = ref_img.device
    kinv, geo = source_geometry(K_ref.to(dev), K_src.to(dev), src_T_ref.to(dev), f32)
    with torch.no_grad():
        wts = weights.detach().to(f32).contiguous()
        total = wts.sum(dim=0).contiguous()
        out = torch.empty(S, N, h, w, device=dev, dtype=f32)
        block_p = 128
        grid = (triton.cdiv(h * w, block_p), S * N)
        _ncc_kernel[grid](
            ref_img.detach().to(f32)[0].contiguous(),
            src_img.detach().to(f32)[:, 0].contiguous(),
            depth.detach().to(f32).contiguous(),
            normal.detach().to(f32).contiguous(),
            kinv, geo,
            offsets.detach().to(device=dev, dtype=torch.int64).contiguous(),
            wts, total, out,
            N, h, w, hs, ws, Q,
            MIN_Z, float(NCC_MIN_VAR), float(NCC_MIN_WEIGHT_FRACTION), float(NCC_INVALID),
            BLOCK_P=block_p,
        )
    return out


__all__ = ["support_correlation", "support_ncc", "unavailable_reason"]
