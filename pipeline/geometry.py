"""Camera geometry of the PatchMatch engine: back-projection, projection, per-pixel plane
homographies and the forward-backward reprojection error of geometric consistency.

Pure torch, device- and dtype-agnostic, vectorised over pixels, candidates and views; no I/O.
Conventions (see `pipeline/types.py`): pixel (u, v) = (column, row) with the top-left pixel centre
at (0, 0); `src_T_ref` (4, 4) maps reference-camera points to source-camera points; depth is the
camera z; a plane is (depth d at pixel p, unit normal n in the reference frame facing the camera),
i.e. the plane through X_p = d K_ref^-1 [p, 1] with normal n, at distance rho = -n . X_p > 0 from
the reference centre. Points on it satisfy n . X = -rho.
"""
from __future__ import annotations

import torch
from torch import Tensor

#: smallest camera z (scene units, relative to 1) treated as "in front of the camera"
MIN_Z = 1e-6
#: weighted NCC of the supporting pixels (`scoring.support_ncc` and the fused kernels): a
#: variance (intensities in [0, 1]) below this makes the NCC invalid
NCC_MIN_VAR = 1e-6
#: weighted NCC: valid samples must carry at least this fraction of the pixel's total weight
NCC_MIN_WEIGHT_FRACTION = 0.5
#: weighted NCC: value returned where the NCC is invalid (the worst correlation)
NCC_INVALID = -1.0


def vec_norm(x: Tensor, dim: int) -> Tensor:
    """Euclidean norm over a 3-vector axis `dim` (keepdim); sqrt of summed squares, which is much
    faster on CPU than linalg.vector_norm over a strided axis."""
    return (x * x).sum(dim=dim, keepdim=True).sqrt()


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> Tensor:
    """Homogeneous pixel centres (3, H, W): rows (u, v, 1), u = column, v = row."""
    v, u = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype),
        torch.arange(w, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


def pixel_rays(K: Tensor, h: int, w: int) -> Tensor:
    """Rays K^-1 [u, v, 1] (3, H, W) of every pixel centre (z component 1), camera frame.

    K: (3, 3) intrinsics at this (H, W) resolution.
    """
    pix = pixel_grid(h, w, device=K.device, dtype=K.dtype)
    return torch.einsum("ij,jhw->ihw", torch.linalg.inv(K), pix)


def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points (..., 3, H, W) of depth maps (..., H, W) through intrinsics K (3, 3)."""
    h, w = depth.shape[-2:]
    rays = pixel_rays(K, h, w)
    return depth.unsqueeze(-3) * rays


def transform_points(b_T_a: Tensor, points: Tensor) -> Tensor:
    """Points (..., 3, H, W) in frame a mapped to frame b by b_T_a (4, 4) (or broadcastable (..., 4, 4)
    with the same leading dims as points)."""
    R = b_T_a[..., :3, :3]
    t = b_T_a[..., :3, 3]
    return torch.einsum("...ij,...jhw->...ihw", R, points) + t[..., :, None, None]


def project(points: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Project camera-frame points (..., 3, H, W) with K (3, 3) or (..., 3, 3).

    Returns (uv (..., 2, H, W) pixel coordinates, z (..., H, W) camera depth). uv is computed with
    z clamped to MIN_Z so it stays finite; callers mask z <= MIN_Z themselves.
    """
    p = torch.einsum("...ij,...jhw->...ihw", K, points)
    z = p[..., 2, :, :]
    zc = z.clamp_min(MIN_Z)
    uv = p[..., :2, :, :] / zc.unsqueeze(-3)
    return uv, z


def plane_distance(depth: Tensor, normal: Tensor, K_ref: Tensor) -> Tensor:
    """rho (..., H, W) = -n . X_p: distance from the reference centre of each pixel's plane.

    depth: (..., H, W) reference depth; normal: (..., 3, H, W) unit normals, reference frame.
    Positive for a plane facing the camera.
    """
    h, w = depth.shape[-2:]
    rays = pixel_rays(K_ref, h, w)
    return -depth * (normal * rays).sum(dim=-3)


def plane_homographies(
    depth: Tensor, normal: Tensor, K_ref: Tensor, K_src: Tensor, src_T_ref: Tensor
) -> Tensor:
    """Per-pixel plane-induced homographies H_src_ref = K_src (R - t n^T / rho) K_ref^-1.

    depth: (N, H, W) candidate depths (reference z); normal: (N, 3, H, W) reference frame;
    K_ref: (3, 3); K_src: (S, 3, 3); src_T_ref: (S, 4, 4).
    Returns (S, N, H, W, 3, 3): maps homogeneous reference pixels on pixel p's plane to source
    pixels (divide by the third coordinate). Pixels with rho <= 0 get a non-finite-free but
    meaningless matrix (rho clamped); callers mask them.
    """
    rho = plane_distance(depth, normal, K_ref).clamp_min(MIN_Z)  # N x H x W
    R = src_T_ref[:, :3, :3]  # S x 3 x 3
    t = src_T_ref[:, :3, 3]  # S x 3
    n = normal.permute(0, 2, 3, 1)  # N x H x W x 3
    tn = t[:, None, None, None, :, None] * (n / rho[..., None])[None, :, :, :, None, :]
    M = R[:, None, None, None] - tn  # S x N x H x W x 3 x 3
    Kinv = torch.linalg.inv(K_ref)
    return K_src[:, None, None, None] @ M @ Kinv


def apply_homography(Hm: Tensor, uv: Tensor) -> tuple[Tensor, Tensor]:
    """Apply homographies (..., 3, 3) to pixels uv (..., 2). Returns (uv' (..., 2), w (...)),
    w the third homogeneous coordinate (the source depth up to a positive factor when the
    homography comes from `plane_homographies`)."""
    x = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    y = (Hm @ x.unsqueeze(-1)).squeeze(-1)
    w = y[..., 2]
    return y[..., :2] / w.clamp_min(MIN_Z).unsqueeze(-1), w


def support_depths(depth: Tensor, normal: Tensor, rays_p: Tensor, rays_q: Tensor) -> Tensor:
    """Depth at ray q of the plane of pixel p: d_q = d_p (n . r_p) / (n . r_q).

    depth (..., H, W); normal (..., 3, H, W); rays_p (3, H, W) rays of the pixels; rays_q
    (3, H, W) rays of the supporting pixels p + o (K^-1 [p + o, 1]). Returns (..., H, W); values
    <= 0 mean the ray of q misses the plane in front of the camera.
    """
    num = (normal * rays_p).sum(dim=-3)
    den = (normal * rays_q).sum(dim=-3)
    den = torch.where(den.abs() < 1e-8, torch.full_like(den, -1e-8), den)
    return depth * num / den


def propagate_plane_depth(
    depth_nb: Tensor, normal_nb: Tensor, rays_nb: Tensor, rays_p: Tensor, fallback: bool = True
) -> Tensor:
    """Depth at pixel p of a neighbour's plane (same formula as `support_depths`).

    depth_nb (..., H, W), normal_nb (..., 3, H, W): the neighbour's plane, gathered to p's grid;
    rays_nb / rays_p: (3, H, W) rays of the neighbour pixel and of p. Where the plane is
    (nearly) parallel to p's ray or behind the camera, returns the neighbour depth itself.
    """
    num = (normal_nb * rays_nb).sum(dim=-3)
    den = (normal_nb * rays_p).sum(dim=-3)
    ok = den < -1e-6
    d = depth_nb * num / torch.where(ok, den, -torch.ones_like(den))
    ok = ok & (d > 0)
    if fallback:
        return torch.where(ok, d, depth_nb)
    return d


def sample_map(map_: Tensor, uv: Tensor, mode: str = "nearest") -> tuple[Tensor, Tensor]:
    """Sample map_ (B, C, Hm, Wm) at pixel coordinates uv (B, 2, H, W) of that map's grid.

    mode 'nearest' (rounding) or 'bilinear' (border-clamped, only inside the image).
    Returns (values (B, C, H, W), inside (B, H, W) bool): samples outside [0, W-1] x [0, H-1]
    (after rounding for nearest) are 0 and flagged False.
    """
    hm, wm = map_.shape[-2:]
    u, v = uv[:, 0], uv[:, 1]
    if mode == "nearest":
        ui = torch.round(u)
        vi = torch.round(v)
        inside = (ui >= 0) & (ui <= wm - 1) & (vi >= 0) & (vi <= hm - 1)
        idx = (vi.clamp(0, hm - 1) * wm + ui.clamp(0, wm - 1)).long()  # B x H x W
        b, c = map_.shape[:2]
        flat = map_.reshape(b, c, hm * wm)
        vals = torch.gather(flat, 2, idx.reshape(b, 1, -1).expand(b, c, -1)).reshape(b, c, *u.shape[1:])
    elif mode == "bilinear":
        inside = (u >= 0) & (u <= wm - 1) & (v >= 0) & (v <= hm - 1)
        gx = 2.0 * u / max(wm - 1, 1) - 1.0
        gy = 2.0 * v / max(hm - 1, 1) - 1.0
        grid = torch.stack([gx, gy], dim=-1)
        vals = torch.nn.functional.grid_sample(
            map_, grid, mode="bilinear", padding_mode="border", align_corners=True
        )
    else:
        raise ValueError(f"unknown sampling mode {mode!r}")
    vals = vals * inside.unsqueeze(1).to(vals.dtype)
    return vals, inside


def reprojection_error(
    depth: Tensor,
    K_ref: Tensor,
    K_src: Tensor,
    src_T_ref: Tensor,
    src_depth: Tensor,
    K_src_map: Tensor | None = None,
    mode: str = "nearest",
    invalid_value: float = float("inf"),
) -> Tensor:
    """Forward-backward reprojection error through the source views' depth maps, ref pixels.

    ref pixel p -> X = d K_ref^-1 p -> source pixel x_s = proj(K_src, src_T_ref X) -> source depth
    D_s(x_s) (sampled on the source map grid, `mode` nearest or bilinear) -> Y = D_s K_src^-1 x_s
    -> ref pixel p' = proj(K_ref, ref_T_src Y); error = ||p' - p||_2.

    depth: (N, H, W) candidate reference depths; K_ref: (3, 3) at (H, W);
    K_src: (S, 3, 3) source intrinsics in the frame x_s is expressed in (this stage's resolution);
    src_T_ref: (S, 4, 4); src_depth: (S, Hm, Wm) source depth maps (0 = invalid), any resolution;
    K_src_map: (S, 3, 3) intrinsics of the src_depth grid (default K_src; the grid coordinates
    of x_s are obtained by mapping through K_src_map K_src^-1, which is exact for rescaled
    intrinsics).
    Returns (S, N, H, W): invalid_value where X is behind the source, x_s falls outside the map,
    D_s <= 0, or Y is behind the reference camera.
    """
    S = K_src.shape[0]
    N, h, w = depth.shape
    dt = depth.dtype
    rays = pixel_rays(K_ref.to(dt), h, w)  # 3 x H x W
    pix = pixel_grid(h, w, device=depth.device, dtype=dt)
    outs = []
    for s in range(S):
        Ks = K_src[s].to(dt)
        R = src_T_ref[s, :3, :3].to(dt)
        t = src_T_ref[s, :3, 3].to(dt)
        A = torch.einsum("ij,jhw->ihw", Ks @ R, rays)  # 3 x H x W: K_s R r_p
        b = Ks @ t  # K_s t
        # source pixel of X = d r_p: x_s = d A + b (homogeneous)
        zs = torch.addcmul(b[2].expand(N, h, w), depth, A[2].expand(N, h, w))
        zc = zs.clamp_min(MIN_Z)
        us = torch.addcmul(b[0].expand(N, h, w), depth, A[0].expand(N, h, w)) / zc
        vs = torch.addcmul(b[1].expand(N, h, w), depth, A[1].expand(N, h, w)) / zc
        if K_src_map is None:
            um, vm = us, vs
        else:
            Am = K_src_map[s].to(dt) @ torch.linalg.inv(Ks)  # affine for rescaled intrinsics
            um = Am[0, 0] * us + Am[0, 1] * vs + Am[0, 2]
            vm = Am[1, 0] * us + Am[1, 1] * vs + Am[1, 2]
        vals, inside = sample_map(src_depth[s][None, None].to(dt), torch.stack([um, vm], 0).reshape(1, 2, N * h, w), mode)
        d_s = vals[0, 0].reshape(N, h, w)
        inside = inside[0].reshape(N, h, w)
        # back to the reference: p' ~ D (K_ref R^T K_s^-1) [u, v, 1] - K_ref R^T t
        M = K_ref.to(dt) @ R.T @ torch.linalg.inv(Ks)
        c = K_ref.to(dt) @ R.T @ t
        xr = d_s * (M[0, 0] * us + M[0, 1] * vs + M[0, 2]) - c[0]
        yr = d_s * (M[1, 0] * us + M[1, 1] * vs + M[1, 2]) - c[1]
        zr = d_s * (M[2, 0] * us + M[2, 1] * vs + M[2, 2]) - c[2]
        zrc = zr.clamp_min(MIN_Z)
        ex = xr / zrc - pix[0]
        ey = yr / zrc - pix[1]
        err = torch.sqrt(ex * ex + ey * ey)
        valid = (zs > MIN_Z) & inside & (d_s > 0) & (zr > MIN_Z)
        outs.append(torch.where(valid, err, torch.full_like(err, invalid_value)))
    return torch.stack(outs, 0)


def random_normals(n: int, rays: Tensor, generator: torch.Generator | None = None, max_angle_deg: float = 80.0) -> Tensor:
    """Random unit normals (n, 3, H, W) facing the camera, uniform on the cap of directions within
    max_angle_deg of -ray (rays (3, H, W), any length)."""
    _, h, w = rays.shape
    dev, dt = rays.device, rays.dtype
    axis = -rays / vec_norm(rays, 0)
    cos_max = torch.cos(torch.deg2rad(torch.tensor(max_angle_deg, dtype=dt)))
    z = 1.0 - torch.rand(n, h, w, generator=generator, device=dev, dtype=dt) * (1.0 - cos_max)
    phi = torch.rand(n, h, w, generator=generator, device=dev, dtype=dt) * (2 * torch.pi)
    r = torch.sqrt((1 - z * z).clamp_min(0))
    local = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=1)  # n x 3 x H x W
    return _rotate_z_to(axis, local)


def _rotate_z_to(axis: Tensor, local: Tensor) -> Tensor:
    """Express local vectors (n, 3, H, W) given in a frame whose z is `axis` (3, H, W) unit."""
    helper = torch.zeros_like(axis)
    helper[0] = 1.0
    alt = torch.zeros_like(axis)
    alt[1] = 1.0
    use_alt = axis[0].abs() > 0.9
    helper = torch.where(use_alt.unsqueeze(0), alt, helper)
    e1 = torch.linalg.cross(helper, axis, dim=0)
    e1 = e1 / vec_norm(e1, 0)
    e2 = torch.linalg.cross(axis, e1, dim=0)
    return local[:, 0:1] * e1 + local[:, 1:2] * e2 + local[:, 2:3] * axis


def perturb_normals(
    normal: Tensor, rays: Tensor, max_angle_deg: float, generator: torch.Generator | None = None
) -> Tensor:
    """Rotate unit normals (N, 3, H, W) by a random angle in [0, max_angle_deg] about a random
    axis; results facing away from the camera (n . ray >= 0, rays (3, H, W)) are flipped about
    the plane orthogonal to the ray until they face it."""
    n_, _, h, w = normal.shape
    dev, dt = normal.device, normal.dtype
    ang = torch.deg2rad(torch.tensor(max_angle_deg, dtype=dt, device=dev))
    theta = torch.rand(n_, h, w, generator=generator, device=dev, dtype=dt) * ang
    phi = torch.rand(n_, h, w, generator=generator, device=dev, dtype=dt) * (2 * torch.pi)
    local = torch.stack(
        [torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)], dim=1
    )
    out = torch.stack([_rotate_z_to(normal[i], local[i : i + 1])[0] for i in range(n_)], dim=0)
    return face_camera(out, rays)


def face_camera(normal: Tensor, rays: Tensor, min_cos: float = 0.05) -> Tensor:
    """Make normals (..., 3, H, W) face the camera: n . r_hat <= -min_cos for unit rays r_hat.

    Normals pointing away are mirrored through the plane orthogonal to the ray; grazing normals
    are tilted towards -r_hat just enough. Returns unit normals.
    """
    r = rays / vec_norm(rays, 0)
    c = (normal * r).sum(dim=-3, keepdim=True)
    n = torch.where(c > 0, normal - 2 * c * r, normal)
    c = (n * r).sum(dim=-3, keepdim=True)
    n = torch.where(c > -min_cos, n - (c + min_cos) * r, n)
    return n / vec_norm(n, -3).clamp_min(1e-12)
