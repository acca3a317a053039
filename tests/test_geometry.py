"""Known-value tests of pipeline/geometry.py and the supporting-pixel primitives of
pipeline/scoring.py (tiny tensors; float64 where values are compared tightly)."""
from __future__ import annotations

import math

import pytest
import torch

from patchflow.pipeline.geometry import (
    apply_homography,
    backproject,
    face_camera,
    perturb_normals,
    pixel_grid,
    pixel_rays,
    plane_distance,
    plane_homographies,
    project,
    random_normals,
    reprojection_error,
    sample_map,
    transform_points,
)
from patchflow.pipeline.scoring import (
    adaptive_support_slots,
    bilateral_weights,
    dense_weights,
    sample_support_mask,
    support_correlation,
    support_ncc,
    support_offsets,
)

F64 = torch.float64


def _K(f=20.0, cx=7.5, cy=5.5, dtype=F64, device="cpu"):
    return torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1.0]], dtype=dtype, device=device)


def _translation(tx=0.0, ty=0.0, tz=0.0, dtype=F64, device="cpu"):
    T = torch.eye(4, dtype=dtype, device=device)
    T[:3, 3] = torch.tensor([tx, ty, tz], dtype=dtype)
    return T


def _rotation(rx, ry, rz, dtype=F64):
    def rot(axis, a):
        c, s = math.cos(a), math.sin(a)
        m = torch.eye(3, dtype=dtype)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        return m

    return rot(2, rz) @ rot(1, ry) @ rot(0, rx)


def _fronto(n, h, w, dtype=F64):
    nrm = torch.zeros(n, 3, h, w, dtype=dtype)
    nrm[:, 2] = -1.0
    return nrm


def test_backproject_project_roundtrip(device):
    K = _K(device=device)
    depth = 1.0 + torch.rand(2, 6, 8, dtype=F64, device=device)
    X = backproject(depth, K)
    assert X.shape == (2, 3, 6, 8)
    torch.testing.assert_close(X[:, 2], depth)
    uv, z = project(X, K)
    torch.testing.assert_close(z, depth)
    torch.testing.assert_close(uv, pixel_grid(6, 8, device=device, dtype=F64)[:2].expand(2, -1, -1, -1))
    # known value: pixel (u, v) = (cx + f, cy) at depth 2 lies at x = 2, y = 0
    X0 = backproject(torch.full((12, 16), 2.0, dtype=F64, device=device), K)
    torch.testing.assert_close(X0[:, 5, 7], torch.tensor([-0.05, -0.05, 2.0], dtype=F64, device=device))


def test_fronto_parallel_homography_is_shift(device):
    # plane z = d, source camera translated by t along x: src pixel = ref pixel + (f t / d, 0)
    f, d, t = 20.0, 2.0, -0.3
    K = _K(f, device=device)
    T = _translation(t, device=device)[None]
    depth = torch.full((1, 12, 16), d, dtype=F64, device=device)
    Hm = plane_homographies(depth, _fronto(1, 12, 16).to(device), K, K[None], T)
    assert Hm.shape == (1, 1, 12, 16, 3, 3)
    pix = pixel_grid(12, 16, device=device, dtype=F64)[:2].permute(1, 2, 0)
    uv, w = apply_homography(Hm[0, 0], pix)
    assert torch.all(w > 0)
    torch.testing.assert_close(uv[..., 0] - pix[..., 0], torch.full((12, 16), f * t / d, dtype=F64, device=device))
    torch.testing.assert_close(uv[..., 1], pix[..., 1])
    # rho of the fronto-parallel plane is its depth
    torch.testing.assert_close(plane_distance(depth, _fronto(1, 12, 16).to(device), K), depth)


def test_homography_matches_point_transfer(device):
    torch.manual_seed(1)
    K = _K(device=device)
    Ks = _K(22.0, 8.0, 5.0, device=device)
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = _rotation(0.05, -0.08, 0.03)
    T[:3, 3] = torch.tensor([0.2, -0.1, 0.05], dtype=F64)
    T = T.to(device)
    rays = pixel_rays(K, 12, 16)
    depth = 1.5 + torch.rand(3, 12, 16, dtype=F64, device=device)
    nrm = random_normals(3, rays, max_angle_deg=50.0)
    Hm = plane_homographies(depth, nrm, K, Ks[None], T[None])[0]
    # a point on pixel p's plane seen at ref pixel q = p + (2, -1) maps where 3D transfer says
    pix = pixel_grid(12, 16, device=device, dtype=F64)
    q = pix.clone()
    q[0] += 2
    q[1] -= 1
    rq = torch.einsum("ij,jhw->ihw", torch.linalg.inv(K), q)
    rho = plane_distance(depth, nrm, K)
    lam = rho / (-(nrm * rq).sum(1))
    X = lam[:, None] * rq[None]
    uv_true, _ = project(transform_points(T, X), Ks)
    uv_h, _ = apply_homography(Hm, q[:2].permute(1, 2, 0).expand(3, -1, -1, -1))
    torch.testing.assert_close(uv_h.permute(0, 3, 1, 2), uv_true)


def test_reprojection_error_zero_for_consistent_maps(device):
    # fronto-parallel plane at z = 2 seen by a source translated along x: its depth map is 2
    K = _K(device=device)
    T = _translation(0.25, 0.05, device=device)[None]
    depth = torch.full((2, 12, 16), 2.0, dtype=F64, device=device)
    src_depth = torch.full((1, 12, 16), 2.0, dtype=F64, device=device)
    for mode in ("nearest", "bilinear"):
        e = reprojection_error(depth, K, K[None], T, src_depth, mode=mode)
        assert e.shape == (1, 2, 12, 16)
        inside = torch.isfinite(e)
        assert inside.float().mean() > 0.6  # most pixels land inside the source
        assert e[inside].abs().max() < 1e-9
        # pixels whose source position is off the right edge are invalid
        assert not torch.isfinite(e[0, 0, :, -1]).any()
    # a wrong candidate depth gives the known error: x-disparity f t (1/d - 1/D) in ref pixels
    e = reprojection_error(torch.full((1, 12, 16), 1.0, dtype=F64, device=device), K, K[None], T, src_depth)
    # ref pixel u -> source u + f t / 1 (depth 1) -> back at depth 2: u + f t (1 - 1/2) (x), same for y
    expected = math.hypot(20 * 0.25 * 0.5, 20 * 0.05 * 0.5)
    fin = torch.isfinite(e)
    assert fin.any()
    torch.testing.assert_close(e[fin], torch.full_like(e[fin], expected))


def test_reprojection_error_rescaled_map(device):
    # source depth map at half resolution with its own intrinsics gives the same zero error
    from patchflow.pipeline.camera import scale_intrinsics

    K = _K(device=device)
    Kh = torch.as_tensor(scale_intrinsics(K.cpu().numpy(), 0.5, 0.5), dtype=F64, device=device)
    T = _translation(0.2, device=device)[None]
    depth = torch.full((1, 12, 16), 2.0, dtype=F64, device=device)
    e = reprojection_error(depth, K, K[None], T, torch.full((1, 6, 8), 2.0, dtype=F64, device=device), K_src_map=Kh[None])
    fin = torch.isfinite(e)
    assert fin.float().mean() > 0.6
    assert e[fin].max() < 1e-9


def test_sample_map_nearest_and_bilinear(device):
    m = torch.arange(12, dtype=F64, device=device).reshape(1, 1, 3, 4)
    uv = torch.tensor([[0.4, 1.6], [2.9, 0.2], [5.0, 1.0]], dtype=F64, device=device).T.reshape(1, 2, 1, 3)
    v, inside = sample_map(m, uv, "nearest")
    assert inside.tolist() == [[[True, True, False]]]
    assert v[0, 0, 0].tolist() == [8.0, 3.0, 0.0]
    v, inside = sample_map(m, uv, "bilinear")
    torch.testing.assert_close(v[0, 0, 0, :2], torch.tensor([0.4 + 4 * 1.6, 2.9 + 4 * 0.2], dtype=F64, device=device))


def test_normals_face_camera(device):
    K = _K(device=device)
    rays = pixel_rays(K, 6, 8)
    g = torch.Generator(device=device).manual_seed(0)
    n = random_normals(4, rays, generator=g, max_angle_deg=60)
    rhat = rays / rays.norm(dim=0, keepdim=True)
    cos = (n * rhat).sum(1)
    assert torch.all(cos <= -math.cos(math.radians(60)) + 1e-9)
    torch.testing.assert_close(n.norm(dim=1), torch.ones(4, 6, 8, dtype=F64, device=device))
    p = perturb_normals(n, rays, 30.0, generator=g)
    assert torch.all((p * rhat).sum(1) < 0)
    ang = torch.rad2deg(torch.acos((p * n).sum(1).clamp(-1, 1)))
    assert ang.max() <= 30.0 + 1e-6 or torch.all((p * rhat).sum(1) <= -0.05 + 1e-9)
    away = -n
    f = face_camera(away, rays)
    assert torch.all((f * rhat).sum(1) < 0)


# --------------------------------------------------------------------------------------------
# supporting-pixel primitives
# --------------------------------------------------------------------------------------------


def _shift_scene(device, C=4, S=1, N=2, h=12, w=16, shift=2):
    """Source = reference shifted by `shift` px (fronto-parallel plane at z = 2, pure x
    translation with f t / d = -shift)."""
    torch.manual_seed(0)
    f, d = 20.0, 2.0
    K = _K(f, device=device)
    ref = torch.rand(C, h, w, dtype=F64, device=device)
    src = torch.zeros(S, C, h, w, dtype=F64, device=device)
    src[..., : w - shift] = ref[..., shift:]
    T = _translation(-shift * d / f, device=device)[None].expand(S, 4, 4).clone()
    depth = torch.full((N, h, w), d, dtype=F64, device=device)
    depth[1:] = 3.0  # wrong candidates
    return K, ref, src, T, depth, _fronto(N, h, w).to(device)


@pytest.mark.parametrize("S,N", [(1, 1), (2, 3), (3, 5)])
def test_support_correlation_shapes(device, S, N):
    K, ref, src, T, _, _ = _shift_scene(device, S=S, N=N)
    depth = 1.5 + torch.rand(N, 12, 16, dtype=F64, device=device)
    nrm = _fronto(N, 12, 16).to(device)
    off = support_offsets(3, device=device)
    out = support_correlation(ref, src, depth, nrm, K, K[None].expand(S, 3, 3), T, off, torch.ones(9, 12, 16, dtype=F64, device=device), 2)
    assert out.shape == (S, N, 2, 12, 16)
    ncc = support_ncc(ref[:1], src[:, :1], depth, nrm, K, K[None].expand(S, 3, 3), T, off, torch.ones(9, 12, 16, dtype=F64, device=device))
    assert ncc.shape == (S, N, 12, 16)
    assert ncc.min() >= -1 and ncc.max() <= 1


def test_support_correlation_known_value_and_chunking(device):
    K, ref, src, T, depth, nrm = _shift_scene(device)
    off = support_offsets(1, device=device)
    wts = torch.rand(9, 12, 16, dtype=F64, device=device)
    out = support_correlation(ref, src, depth, nrm, K, K[None], T, off, wts, 2)
    # at the right depth the warped sample equals ref(p + o) where it is inside both images
    expect = torch.zeros(2, 12, 16, dtype=F64, device=device)
    for q, (dx, dy) in enumerate(off.tolist()):
        for v in range(12):
            for u in range(16):
                uu, vv = u + dx, v + dy
                if 0 <= uu < 16 and 0 <= vv < 12 and uu - 2 >= 0:
                    prod = ref[:, vv, uu] ** 2
                    expect[:, v, u] += wts[q, v, u] * prod.reshape(2, 2).mean(1)
    torch.testing.assert_close(out[0, 0], expect)
    small = support_correlation(ref, src, depth, nrm, K, K[None], T, off, wts, 2, chunk_elements=50)
    torch.testing.assert_close(small, out)
    ncc = support_ncc(ref[:1], src[:, :1], depth, nrm, K, K[None], T, off, torch.ones(9, 12, 16, dtype=F64, device=device))
    interior = ncc[0, 0, 1:-1, 3:-1]
    torch.testing.assert_close(interior, torch.ones_like(interior))
    assert ncc[0, 1, 1:-1, 3:-1].mean() < 0.9  # wrong depth correlates worse


def test_support_correlation_matches_homography_reference(device):
    torch.manual_seed(3)
    h, w, C, S, N = 10, 12, 4, 2, 3
    K = _K(18.0, 5.5, 4.5, device=device)
    T = torch.eye(4, dtype=F64).repeat(S, 1, 1)
    T[0, :3, 3] = torch.tensor([-0.2, 0.0, 0.02], dtype=F64)
    T[1, :3, :3] = _rotation(0.04, -0.03, 0.02)
    T[1, :3, 3] = torch.tensor([0.1, 0.1, 0.0], dtype=F64)
    T = T.to(device)
    ref = torch.randn(C, h, w, dtype=F64, device=device)
    src = torch.randn(S, C, h, w, dtype=F64, device=device)
    depth = 1.5 + torch.rand(N, h, w, dtype=F64, device=device)
    nrm = random_normals(N, pixel_rays(K, h, w), max_angle_deg=40.0)
    off = support_offsets(2, device=device)
    wts = torch.rand(9, h, w, dtype=F64, device=device)
    out = support_correlation(ref, src, depth, nrm, K, K[None].expand(S, 3, 3), T, off, wts, 2)
    Hm = plane_homographies(depth, nrm, K, K[None].expand(S, 3, 3), T)
    expect = torch.zeros_like(out)
    pix = pixel_grid(h, w, device=device, dtype=F64)[:2].permute(1, 2, 0)
    for q, (dx, dy) in enumerate(off.tolist()):
        pq = pix + torch.tensor([dx, dy], dtype=F64, device=device)
        uv, wz = apply_homography(Hm, pq.expand(S, N, h, w, 2))
        rin = (pq[..., 0] >= 0) & (pq[..., 0] <= w - 1) & (pq[..., 1] >= 0) & (pq[..., 1] <= h - 1)
        ok = (wz > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1) & rin
        vals, _ = sample_map(src, uv.permute(0, 4, 1, 2, 3).reshape(S, 2, N * h, w), "bilinear")
        vals = vals.reshape(S, C, N, h, w)
        rq = torch.zeros(C, h, w, dtype=F64, device=device)
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        rq = ref[:, (ys + dy).clamp(0, h - 1), (xs + dx).clamp(0, w - 1)] * rin
        prod = (vals * rq[None, :, None]).reshape(S, 2, 2, N, h, w).mean(2).permute(0, 2, 1, 3, 4)
        expect += prod * (ok * wts[q])[:, :, None]
    torch.testing.assert_close(out, expect)


def test_support_correlation_gradcheck(device):
    torch.manual_seed(0)
    h, w = 5, 6
    K = _K(8.0, 2.5, 2.0, device=device)
    T = _translation(-0.15, 0.05, device=device)[None]
    ref = torch.randn(2, h, w, dtype=F64, device=device, requires_grad=True)
    src = torch.randn(1, 2, h, w, dtype=F64, device=device, requires_grad=True)
    wts = torch.rand(9, h, w, dtype=F64, device=device, requires_grad=True)
    depth = torch.full((2, h, w), 2.0, dtype=F64, device=device) + 0.137 * torch.arange(2, dtype=F64, device=device)[:, None, None]
    nrm = _fronto(2, h, w).to(device)
    off = support_offsets(1, device=device)

    def fn(r, s, wt):
        return support_correlation(r, s, depth, nrm, K, K[None], T, off, wt, 2)

    assert torch.autograd.gradcheck(fn, (ref, src, wts), eps=1e-6, atol=1e-6)


def test_bilateral_weights_and_adaptive_mask(device):
    img = torch.rand(1, 8, 10, dtype=F64, device=device)
    off = support_offsets(2, device=device)
    wts = bilateral_weights(img, off, 0.2, 3.0)
    assert wts.shape == (9, 8, 10)
    torch.testing.assert_close(wts[4], torch.ones(8, 10, dtype=F64, device=device))
    assert torch.all(wts[0, :2] == 0) and torch.all(wts[:, :, :2][0] == 0)  # (-2,-2) outside at the top-left
    g = torch.Generator(device=device).manual_seed(0)
    m = sample_support_mask(torch.rand(9, 8, 10, dtype=F64, device=device) + 0.01, 3, g)
    assert torch.all(m[4] == 1)
    assert torch.all(m.sum(0) == 4)
    # zero-weight supports are never drawn while enough positive ones exist
    p = torch.ones(9, 8, 10, dtype=F64, device=device)
    p[:4] = 0.0
    m = sample_support_mask(p, 3, g)
    assert torch.all(m[:4] == 0)
    assert torch.all(sample_support_mask(p, 8, g) == 1)
    # the engine's weights: dropped supports are zero, the kept ones sum to the full pattern's sum
    full = torch.rand(9, 8, 10, dtype=F64, device=device) + 0.01
    w = dense_weights(*adaptive_support_slots(full, 3, g), 9)
    assert torch.all((w > 0).sum(0) == 4) and torch.all(w[4] > 0)
    torch.testing.assert_close(w.sum(0), full.sum(0))
    assert adaptive_support_slots(full, 8, g) is None  # all 8 kept: the weights as they are


def test_support_correlation_grad_through_depth(device):
    K = _K(8.0, 2.5, 2.0, device=device)
    T = _translation(-0.15, 0.05, device=device)[None]
    torch.manual_seed(1)
    ref = torch.randn(2, 5, 6, dtype=F64, device=device)
    src = torch.randn(1, 2, 5, 6, dtype=F64, device=device)
    depth = torch.full((1, 5, 6), 2.1, dtype=F64, device=device, requires_grad=True)
    nrm = _fronto(1, 5, 6).to(device)
    out = support_correlation(ref, src, depth, nrm, K, K[None], T, support_offsets(1, device=device), torch.ones(9, 5, 6, dtype=F64, device=device), 1)
    out.sum().backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all() and depth.grad.abs().sum() > 0
