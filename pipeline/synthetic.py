"""Procedural synthetic multi-view scenes with exact depth, normals and sparse points.

Owns analytic geometry (planes, boxes, spheres, cylinders) rendered by exact ray casting in
numpy, with solid procedural textures, Lambertian shading and mild per-view gain/bias.
Pure numpy: never opens files (`service/demo_scene.py` writes scenes to disk).

Conventions (as in `pipeline/types.py`): pixel centres at integer (u, v), top-left (0, 0);
`cam_T_world` world-to-camera, camera looks along +z, y down; depth is camera z; normals are
unit vectors in each camera frame facing that camera. The world frame has z up; the ground
plane is z = 0. Units are arbitrary "metres" (objects ~0.3-1 unit, cameras ~4 units away).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from patchflow.pipeline.camera import look_at

__all__ = [
    "SyntheticScene",
    "Primitive",
    "make_scene",
    "sample_surface",
    "cast_rays",
    "cast_depth",
    "view_pairs",
    "KINDS",
]

KINDS = ("demo", "plane", "training", "steps")
_EPS = 1e-6


# --------------------------------------------------------------------------------------------
# geometry


@dataclass
class Primitive:
    """One analytic surface in its own local frame.

    kind: 'rect' (plane z=0, |x|<=a, |y|<=b; a or b may be inf), 'box' (|x|<=a, |y|<=b,
        |z|<=c), 'sphere' (radius a at the origin), 'cylinder' (axis z, radius a, |z|<=c, capped).
    world_T_local: (4, 4) float64 rigid transform, local -> world.
    size: (a, b, c) half extents / radius as above.
    texture: dict of texture parameters (palette, frequencies, contrast, checker size).
    """

    kind: str
    world_T_local: np.ndarray
    size: tuple[float, float, float]
    texture: dict = field(default_factory=dict)

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit along rays x = origin + t * dirs, t > 0.

        origin: (3,) float64 world; dirs: (P, 3) float64 world (any length).
        Returns t (P,) float64 (inf where missed) and normal (P, 3) float64 world, outward.
        """
        R = self.world_T_local[:3, :3]
        c = self.world_T_local[:3, 3]
        o = R.T @ (origin - c)  # local origin (3,)
        d = dirs @ R  # local directions (P, 3) = (R^T d^T)^T
        fn = {"rect": _hit_rect, "box": _hit_box, "sphere": _hit_sphere, "cylinder": _hit_cylinder}
        t, n_local = fn[self.kind](o, d, self.size)
        return t, n_local @ R.T

    def local_points(self, x_world: np.ndarray) -> np.ndarray:
        """(P, 3) world points -> (P, 3) local points."""
        R = self.world_T_local[:3, :3]
        return (x_world - self.world_T_local[:3, 3]) @ R


def _hit_rect(o, d, size):
    a, b, _ = size
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[:, 2]
    x = o[0] + t * d[:, 0]
    y = o[1] + t * d[:, 1]
    ok = np.isfinite(t) & (t > _EPS) & (np.abs(x) <= a) & (np.abs(y) <= b)
    t = np.where(ok, t, np.inf)
    n = np.zeros_like(d)
    n[:, 2] = 1.0
    return t, n


def _hit_box(o, d, size):
    half = np.asarray(size, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    t1 = np.nan_to_num(t1, nan=-np.inf)
    t2 = np.nan_to_num(t2, nan=np.inf)
    tmin3 = np.minimum(t1, t2)
    tmax3 = np.maximum(t1, t2)
    tnear = tmin3.max(axis=1)
    tfar = tmax3.min(axis=1)
    axis_near = tmin3.argmax(axis=1)
    axis_far = tmax3.argmin(axis=1)
    hit = (tnear <= tfar) & (tfar > _EPS)
    outside = tnear > _EPS
    t = np.where(outside, tnear, tfar)
    axis = np.where(outside, axis_near, axis_far)
    t = np.where(hit, t, np.inf)
    n = np.zeros_like(d)
    rows = np.arange(len(d))
    # outward normal: sign of the local hit coordinate on the hit axis
    p_axis = o[axis] + np.where(hit, t, 0.0) * d[rows, axis]
    n[rows, axis] = np.where(np.isfinite(t), np.sign(p_axis), 1.0)
    return t, n


def _hit_sphere(o, d, size):
    r = size[0]
    A = np.einsum("pi,pi->p", d, d)
    B = 2.0 * d @ o
    C = o @ o - r * r
    disc = B * B - 4 * A * C
    sq = np.sqrt(np.maximum(disc, 0.0))
    t0 = (-B - sq) / (2 * A)
    t1 = (-B + sq) / (2 * A)
    t = np.where(t0 > _EPS, t0, t1)
    t = np.where((disc >= 0) & (t > _EPS), t, np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n = p / r
    return t, n


def _hit_cylinder(o, d, size):
    r, _, h = size
    A = d[:, 0] ** 2 + d[:, 1] ** 2
    B = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    C = o[0] ** 2 + o[1] ** 2 - r * r
    disc = B * B - 4 * A * C
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = np.stack([(-B - sq) / (2 * A), (-B + sq) / (2 * A)], axis=1)
    ts = np.nan_to_num(ts, nan=np.inf)
    z = o[2] + ts * d[:, 2:3]
    ok = (disc[:, None] >= 0) & (ts > _EPS) & (np.abs(z) <= h)
    ts = np.where(ok, ts, np.inf)
    t_side = ts.min(axis=1)
    # caps
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = np.stack([(h - o[2]) / d[:, 2], (-h - o[2]) / d[:, 2]], axis=1)
    tc = np.nan_to_num(tc, nan=np.inf, posinf=np.inf, neginf=np.inf)
    xc = o[0] + tc * d[:, 0:1]
    yc = o[1] + tc * d[:, 1:2]
    okc = (tc > _EPS) & (xc**2 + yc**2 <= r * r)
    tc = np.where(okc, tc, np.inf)
    cap_idx = tc.argmin(axis=1)
    t_cap = tc.min(axis=1)
    t = np.minimum(t_side, t_cap)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n = np.zeros_like(d)
    side = t_side <= t_cap
    n[:, 0] = np.where(side, p[:, 0] / r, 0.0)
    n[:, 1] = np.where(side, p[:, 1] / r, 0.0)
    n[:, 2] = np.where(side, 0.0, np.where(cap_idx == 0, 1.0, -1.0))
    return t, n


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# --------------------------------------------------------------------------------------------
# textures


def _mix32(h: np.ndarray) -> np.ndarray:
    """Avalanche a uint32 array -> float64 in [0, 1)."""
    with np.errstate(over="ignore"):
        h = h ^ (h >> np.uint32(13))
        h = h * np.uint32(0x5BD1E995)
        h = h ^ (h >> np.uint32(15))
        h = h * np.uint32(0x27D4EB2F)
        h = h ^ (h >> np.uint32(16))
    return h.astype(np.float64) * (1.0 / 4294967296.0)


_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def value_noise(p: np.ndarray, freq: float, seed: int) -> np.ndarray:
    """Trilinear value noise in [0, 1] at points p (P, 3) float64, lattice spacing 1/freq."""
    q = p * freq
    i = np.floor(q)
    f = q - i
    f = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    salt = np.uint32((seed * 0x165667B1 + 0x27D4EB2F) & 0xFFFFFFFF)
    with np.errstate(over="ignore"):
        # per-axis hashed lattice coordinates for the two corners along that axis
        hx = [(i[:, 0] + k).astype(np.uint32) * _PRIMES[0] for k in (0, 1)]
        hy = [(i[:, 1] + k).astype(np.uint32) * _PRIMES[1] for k in (0, 1)]
        hz = [(i[:, 2] + k).astype(np.uint32) * _PRIMES[2] ^ salt for k in (0, 1)]
    w = [(1.0 - f[:, a], f[:, a]) for a in range(3)]
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            hxy = hx[dx] ^ hy[dy]
            wxy = w[0][dx] * w[1][dy]
            for dz in (0, 1):
                out += wxy * w[2][dz] * _mix32(hxy ^ hz[dz])
    return out


def fbm(p: np.ndarray, base_freq: float, octaves: int, seed: int, max_freq: float) -> np.ndarray:
    """Multi-octave value noise in about [0, 1]; octaves above `max_freq` fade out (anti-alias)."""
    total = np.zeros(len(p))
    norm = 0.0
    amp = 1.0
    freq = base_freq
    for k in range(octaves):
        w = amp * float(np.clip(2.0 - freq / max_freq * 2.0, 0.0, 1.0))  # 1 below max/2, 0 at max
        if w > 0:
            total += w * value_noise(p, freq, seed + 101 * k)
        norm += amp
        amp *= 0.8
        freq *= 2.0
    return total / max(norm, 1e-9)


def _albedo(prim: Primitive, x_world: np.ndarray, seed: int, max_freq: float) -> np.ndarray:
    """(P, 3) float64 albedo in [0, 1] of world points on `prim` (a solid texture)."""
    tex = prim.texture
    p = prim.local_points(x_world)
    s = int(tex.get("seed", 0)) + seed * 7919
    c0 = np.asarray(tex.get("color0", (0.8, 0.7, 0.5)), np.float64)
    c1 = np.asarray(tex.get("color1", (0.2, 0.3, 0.5)), np.float64)
    contrast = float(tex.get("contrast", 1.0))
    base = float(tex.get("freq", 4.0))
    n = fbm(p, base, int(tex.get("octaves", 5)), s, max_freq)
    # blobs: thresholded low-frequency noise picks between two palette colours
    blob = value_noise(p, base * 0.5, s + 7)
    mix = np.clip((blob - 0.5) * 6.0 + 0.5, 0.0, 1.0)
    col = c0[None] * (1 - mix[:, None]) + c1[None] * mix[:, None]
    lum = 1.0 + 0.65 * contrast * np.tanh((n - 0.5) * 5.0)
    out = col * lum[:, None]
    checker = float(tex.get("checker", 0.0))
    if checker > 0:
        cell = np.floor(p[:, 0] / checker) + np.floor(p[:, 1] / checker) + np.floor(p[:, 2] / checker)
        out = out * (0.75 + 0.25 * contrast * (np.mod(cell, 2.0) * 2 - 1))[:, None]
    # a second, independent noise per channel gives colour texture
    hue = value_noise(p, base * 2.0, s + 13) - 0.5
    out = out + 0.12 * contrast * np.stack([hue, -hue, 0.5 * hue], axis=1)
    return np.clip(out, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# scene


@dataclass
class SyntheticScene:
    """A rendered synthetic scene; all arrays numpy.

    kind, seed: how it was made (`make_scene(kind, ..., seed=seed)` reproduces it exactly).
    names: N image names ("%08d.png").
    images: (N, H, W, 3) uint8 RGB.
    K: (N, 3, 3) float64 intrinsics, (0, 0) pixel-centre convention.
    cam_T_world: (N, 4, 4) float64 world-to-camera.
    depth: (N, H, W) float32 camera z; 0 where no surface.
    normal: (N, H, W, 3) float32 unit normals in each camera frame, facing the camera (0 where
        no surface).
    primitive_id: (N, H, W) int16 index into `primitives` of the visible surface, -1 = none.
    points, point_normals: (P, 3) float32 world surface samples and their world normals
        (visible in at least one view; see `sample_surface`).
    sparse_points: (M, 3) float64 world points (like a COLMAP model's points3D).
    sparse_colors: (M, 3) uint8 colour of each sparse point (from its first observation).
    obs_ids: N arrays (M_i,) int64: sparse point ids observed by view i.
    obs_uv: N arrays (M_i, 2) float64: their pixel positions (u, v) in view i, (0, 0) convention.
    depth_ranges: (N, 2) float64 (min, max) camera depth of the visible surface, widened 5%.
    primitives: the analytic geometry (for exact ray casting with `cast_rays`).
    light_dir: (3,) world direction towards the light; gains, biases: (N,) per-view photometry.
    """

    kind: str
    seed: int
    names: list[str]
    images: np.ndarray
    K: np.ndarray
    cam_T_world: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    primitive_id: np.ndarray
    points: np.ndarray
    point_normals: np.ndarray
    sparse_points: np.ndarray
    sparse_colors: np.ndarray
    obs_ids: list[np.ndarray]
    obs_uv: list[np.ndarray]
    depth_ranges: np.ndarray
    primitives: list[Primitive]
    light_dir: np.ndarray
    gains: np.ndarray
    biases: np.ndarray

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])


def _pixel_rays(K: np.ndarray, cam_T_world: np.ndarray, uv: np.ndarray):
    """World origin (3,) and world directions (P, 3) with unit camera z (so t = depth)."""
    R = cam_T_world[:3, :3]
    t = cam_T_world[:3, 3]
    center = -R.T @ t
    Kinv = np.linalg.inv(K)
    d_cam = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ Kinv.T
    d_cam = d_cam / d_cam[:, 2:3]
    return center, d_cam @ R  # (R^T d)^T


def cast_rays(
    primitives: list[Primitive], K: np.ndarray, cam_T_world: np.ndarray, uv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ray casting of pixel positions through the analytic scene.

    K: (3, 3) float64, (0, 0) convention; cam_T_world: (4, 4) float64; uv: (P, 2) float64 pixel
    positions (u, v), any sub-pixel values.
    Returns depth (P,) float64 camera z (0 = no surface), normal (P, 3) float64 in the camera
    frame facing the camera, prim (P,) int64 primitive index (-1 = none).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    center, dirs = _pixel_rays(K, cam_T_world, uv)
    best_t = np.full(len(uv), np.inf)
    best_n = np.zeros((len(uv), 3))
    best_i = np.full(len(uv), -1, np.int64)
    for i, prim in enumerate(primitives):
        t, n = prim.intersect(center, dirs)
        closer = t < best_t
        best_t = np.where(closer, t, best_t)
        best_n[closer] = n[closer]
        best_i[closer] = i
    hit = np.isfinite(best_t)
    R = cam_T_world[:3, :3]
    n_cam = best_n @ R.T
    d_cam = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(K).T
    flip = np.einsum("pi,pi->p", n_cam, d_cam) > 0
    n_cam[flip] *= -1
    n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
    n_cam[~hit] = 0
    depth = np.where(hit, best_t, 0.0)
    return depth, n_cam, best_i


def cast_depth(scene: SyntheticScene, view: int, uv: np.ndarray) -> np.ndarray:
    """Exact depth (P,) float64 of view `view` at pixel positions uv (P, 2); 0 = no surface."""
    return cast_rays(scene.primitives, scene.K[view], scene.cam_T_world[view], uv)[0]


def _rect(center, R, a, b, **tex) -> Primitive:
    return Primitive("rect", _pose(R, center), (a, b, 0.0), tex)


def _layout_demo(rng: np.random.Generator) -> tuple[list[Primitive], np.ndarray]:
    """A little scene with objects on a plane in front of a wall; returns (prims, target)."""
    prims = [
        # ground (z = 0), checker + noise
        _rect((0, 0, 0), np.eye(3), 3.0, 3.0, seed=1, color0=(0.75, 0.65, 0.45),
              color1=(0.45, 0.55, 0.35), freq=3.0, checker=0.35, contrast=1.0),
        # back wall (plane y = 1.6), normal towards -y
        _rect((0, 1.6, 1.5), _rot_x(np.pi / 2), 3.0, 1.5, seed=2, color0=(0.7, 0.7, 0.75),
              color1=(0.6, 0.35, 0.3), freq=4.0, contrast=1.0),
        # a low-texture panel on the wall, slightly in front
        _rect((1.1, 1.55, 0.9), _rot_x(np.pi / 2), 0.45, 0.35, seed=3, color0=(0.85, 0.85, 0.8),
              color1=(0.82, 0.83, 0.8), freq=2.0, contrast=0.06),
        # axis-aligned box
        Primitive("box", _pose(np.eye(3), (-0.7, 0.2, 0.3)), (0.3, 0.3, 0.3),
                  dict(seed=4, color0=(0.8, 0.3, 0.2), color1=(0.9, 0.8, 0.3), freq=6.0)),
        # rotated box (depth discontinuities, slanted faces)
        Primitive("box", _pose(_rot_z(0.6), (0.55, 0.6, 0.22)), (0.35, 0.18, 0.22),
                  dict(seed=5, color0=(0.3, 0.5, 0.8), color1=(0.9, 0.9, 0.9), freq=7.0)),
        # sphere (curved)
        Primitive("sphere", _pose(np.eye(3), (0.05, -0.2, 0.32)), (0.32, 0, 0),
                  dict(seed=6, color0=(0.9, 0.6, 0.6), color1=(0.3, 0.6, 0.4), freq=6.0)),
        # cylinder (curved + caps)
        Primitive("cylinder", _pose(np.eye(3), (-0.2, 0.95, 0.45)), (0.2, 0, 0.45),
                  dict(seed=7, color0=(0.6, 0.5, 0.8), color1=(0.95, 0.7, 0.2), freq=6.0)),
        # slanted ramp
        _rect((1.05, -0.35, 0.18), _rot_z(-0.3) @ _rot_x(0.45), 0.3, 0.3, seed=8,
              color0=(0.5, 0.8, 0.6), color1=(0.2, 0.2, 0.3), freq=6.0),
    ]
    return prims, np.array([0.0, 0.4, 0.4])


def _layout_plane(rng: np.random.Generator) -> tuple[list[Primitive], np.ndarray]:
    """One large textured plane slanted ~30 degrees (about the x axis) from fronto-parallel."""
    R = _rot_x(np.pi / 2 - np.deg2rad(30.0))  # faces -y (the cameras), tilted 30 deg up
    prims = [_rect((0, 0.0, 0.6), R, 6.0, 6.0, seed=11, color0=(0.8, 0.7, 0.5),
                   color1=(0.3, 0.4, 0.7), freq=5.0, contrast=1.0)]
    return prims, np.array([0.0, 0.0, 0.6])


def _layout_steps(rng: np.random.Generator) -> tuple[list[Primitive], np.ndarray]:
    """Fronto-parallel slabs at several depths: sharp depth discontinuities."""
    prims = [
        _rect((0, 2.0, 1.2), _rot_x(np.pi / 2), 4.0, 2.5, seed=21, color0=(0.7, 0.7, 0.7),
              color1=(0.5, 0.3, 0.3), freq=3.0),
        _rect((0, 0, 0), np.eye(3), 4.0, 4.0, seed=22, color0=(0.6, 0.6, 0.5),
              color1=(0.4, 0.5, 0.3), freq=3.0, checker=0.4),
    ]
    xs = [-1.0, -0.35, 0.3, 0.95]
    ys = [1.2, 0.6, 0.0, -0.6]
    for k, (x, y) in enumerate(zip(xs, ys)):
        prims.append(Primitive("box", _pose(np.eye(3), (x, y, 0.5)), (0.3, 0.1, 0.5),
                               dict(seed=23 + k, color0=tuple(rng.uniform(0.3, 0.9, 3)),
                                    color1=tuple(rng.uniform(0.1, 0.9, 3)), freq=6.0)))
    return prims, np.array([0.0, 0.3, 0.5])


def _layout_training(rng: np.random.Generator) -> tuple[list[Primitive], np.ndarray]:
    """Random layout: ground, back wall, 3-7 random boxes/spheres/cylinders/slanted planes."""
    def palette():
        return tuple(rng.uniform(0.15, 0.95, 3)), tuple(rng.uniform(0.15, 0.95, 3))

    c0, c1 = palette()
    prims = [_rect((0, 0, 0), _rot_z(rng.uniform(0, np.pi)), 4.0, 4.0, seed=int(rng.integers(1e6)),
                   color0=c0, color1=c1, freq=rng.uniform(2, 5),
                   checker=float(rng.choice([0.0, rng.uniform(0.2, 0.6)])))]
    c0, c1 = palette()
    wall_y = rng.uniform(1.3, 2.2)
    prims.append(_rect((0, wall_y, 1.5), _rot_x(np.pi / 2 + rng.uniform(-0.2, 0.2)), 4.0, 1.6,
                       seed=int(rng.integers(1e6)), color0=c0, color1=c1, freq=rng.uniform(2, 5)))
    for _ in range(int(rng.integers(3, 8))):
        kind = rng.choice(["box", "sphere", "cylinder", "rect"])
        c0, c1 = palette()
        tex = dict(seed=int(rng.integers(1e6)), color0=c0, color1=c1, freq=rng.uniform(4, 9),
                   contrast=float(rng.choice([1.0, 1.0, 1.0, 0.1])))
        x, y = rng.uniform(-1.2, 1.2), rng.uniform(-0.8, wall_y - 0.4)
        if kind == "box":
            h = rng.uniform(0.1, 0.45)
            prims.append(Primitive("box", _pose(_rot_z(rng.uniform(0, np.pi)), (x, y, h)),
                                   (rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.4), h), tex))
        elif kind == "sphere":
            r = rng.uniform(0.12, 0.4)
            prims.append(Primitive("sphere", _pose(np.eye(3), (x, y, r + rng.uniform(0, 0.3))),
                                   (r, 0, 0), tex))
        elif kind == "cylinder":
            h = rng.uniform(0.15, 0.6)
            R = np.eye(3) if rng.uniform() < 0.7 else _rot_x(np.pi / 2) @ _rot_z(rng.uniform(0, 3))
            prims.append(Primitive("cylinder", _pose(R, (x, y, h)), (rng.uniform(0.1, 0.3), 0, h),
                                   tex))
        else:
            R = _rot_z(rng.uniform(-1, 1)) @ _rot_x(rng.uniform(0.3, 1.3))
            prims.append(Primitive("rect", _pose(R, (x, y, rng.uniform(0.2, 0.6))),
                                   (rng.uniform(0.15, 0.4), rng.uniform(0.15, 0.4), 0), tex))
    return prims, np.array([0.0, 0.3, 0.35])


_LAYOUTS = {
    "demo": _layout_demo,
    "plane": _layout_plane,
    "steps": _layout_steps,
    "training": _layout_training,
}


def _cameras(kind: str, n: int, height: int, width: int, target: np.ndarray,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Cameras on an arc in front of the scene looking at `target`: (K (N,3,3), cam_T_world)."""
    f = 0.9 * width  # ~58 degrees horizontal field of view
    K = np.array([[f, 0, (width - 1) / 2.0], [0, f, (height - 1) / 2.0], [0, 0, 1.0]])
    if kind == "training":
        radius = rng.uniform(2.8, 4.0)
        elev = rng.uniform(0.25, 0.55)
        span = rng.uniform(0.6, 1.2)
        azim0 = rng.uniform(-0.3, 0.3)
    elif kind == "plane":
        radius, elev, span, azim0 = 3.0, 0.2, 0.6, 0.0
    else:
        radius, elev, span, azim0 = 3.4, 0.38, 0.9, 0.0
    azims = azim0 + (np.linspace(-span / 2, span / 2, n) if n > 1 else np.zeros(1))
    Ts = []
    for k, a in enumerate(azims):
        jitter = rng.normal(0, 0.03, 3) if kind == "training" else np.zeros(3)
        c = target + radius * np.array(
            [np.sin(a) * np.cos(elev), -np.cos(a) * np.cos(elev), np.sin(elev)]
        ) + jitter
        # small alternating height changes so the ring is not degenerate
        c[2] += 0.08 * ((k % 2) * 2 - 1) if n > 2 else 0.0
        Ts.append(look_at(c, target + (jitter if kind == "training" else 0)))
    return np.repeat(K[None], n, axis=0), np.stack(Ts)


def make_scene(
    kind: str = "demo", num_views: int = 8, height: int = 96, width: int = 128, seed: int = 0,
    num_surface_points: int = 20000, num_sparse_points: int = 1500,
) -> SyntheticScene:
    """Render a synthetic scene by exact ray casting.

    kind: 'demo' (objects on a plane before a wall), 'plane' (one slanted textured plane),
        'training' (random layout per seed), 'steps' (depth discontinuities).
    Returns a SyntheticScene (see its docstring for shapes, dtypes and frames); deterministic
    for the same arguments.
    """
    if kind not in _LAYOUTS:
        raise ValueError(f"unknown synthetic scene kind {kind!r}; expected one of {KINDS}")
    if num_views < 1 or height < 2 or width < 2:
        raise ValueError("num_views >= 1 and height, width >= 2 required")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    prims, target = _LAYOUTS[kind](rng)
    K, cam_T_world = _cameras(kind, num_views, height, width, target, rng)
    light = np.array([0.4, -0.6, 0.9]) + (rng.normal(0, 0.2, 3) if kind == "training" else 0)
    light = light / np.linalg.norm(light)
    gains = rng.uniform(0.9, 1.1, num_views)
    biases = rng.uniform(-0.03, 0.03, num_views)

    # texture band limit: half a cycle per pixel at the nominal depth
    nominal_depth = float(np.linalg.norm(camera_centers(cam_T_world) - target, axis=1).mean())
    max_freq = 0.5 * K[0, 0, 0] / nominal_depth

    vv, uu = np.mgrid[0:height, 0:width]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    N = num_views
    images = np.zeros((N, height, width, 3), np.uint8)
    depth = np.zeros((N, height, width), np.float32)
    normal = np.zeros((N, height, width, 3), np.float32)
    prim_id = np.full((N, height, width), -1, np.int16)
    noise_rng = np.random.default_rng([seed, 99])
    for i in range(N):
        d, n_cam, pid = cast_rays(prims, K[i], cam_T_world[i], uv)
        hit = pid >= 0
        R = cam_T_world[i, :3, :3]
        center, dirs = _pixel_rays(K[i], cam_T_world[i], uv)
        x_world = center + d[:, None] * dirs
        color = np.empty((len(uv), 3))
        # background: a smooth sky gradient (no surface, depth 0)
        color[:] = (0.55 + 0.25 * (1 - uv[:, 1:2] / height)) * np.array([[0.7, 0.8, 1.0]])
        n_world = n_cam @ R  # camera -> world
        for k, prim in enumerate(prims):
            m = pid == k
            if not m.any():
                continue
            alb = _albedo(prim, x_world[m], seed, max_freq)
            lam = np.clip(n_world[m] @ light, 0.0, 1.0)
            color[m] = alb * (0.6 + 0.4 * lam)[:, None]
        color = color * gains[i] + biases[i]
        color = color + noise_rng.normal(0, 0.004, color.shape)
        images[i] = np.clip(np.round(color * 255), 0, 255).reshape(height, width, 3).astype(np.uint8)
        depth[i] = d.reshape(height, width).astype(np.float32)
        normal[i] = n_cam.reshape(height, width, 3).astype(np.float32)
        prim_id[i] = np.where(hit, pid, -1).reshape(height, width).astype(np.int16)

    depth_ranges = np.zeros((N, 2))
    for i in range(N):
        valid = depth[i][depth[i] > 0]
        if valid.size:
            depth_ranges[i] = (0.95 * valid.min(), 1.05 * valid.max())
        else:
            depth_ranges[i] = (0.1, 10.0)

    scene = SyntheticScene(
        kind=kind, seed=seed, names=[f"{i:08d}.png" for i in range(N)], images=images, K=K,
        cam_T_world=cam_T_world, depth=depth, normal=normal, primitive_id=prim_id,
        points=np.zeros((0, 3), np.float32), point_normals=np.zeros((0, 3), np.float32),
        sparse_points=np.zeros((0, 3)), sparse_colors=np.zeros((0, 3), np.uint8),
        obs_ids=[], obs_uv=[], depth_ranges=depth_ranges, primitives=prims, light_dir=light,
        gains=gains, biases=biases,
    )
    scene.points, scene.point_normals = sample_surface(scene, num_surface_points, seed)
    _make_sparse(scene, num_sparse_points, np.random.default_rng([seed, 7]))
    return scene


def camera_centers(cam_T_world: np.ndarray) -> np.ndarray:
    """(N, 3) world camera centres of (N, 4, 4) world-to-camera transforms."""
    R = cam_T_world[:, :3, :3]
    t = cam_T_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)


def _backproject(scene: SyntheticScene, view: int, uv: np.ndarray, d: np.ndarray) -> np.ndarray:
    """World points (P, 3) float64 of pixels uv (P, 2) at depths d (P,) in `view`."""
    Kinv = np.linalg.inv(scene.K[view])
    x_cam = (np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ Kinv.T) * d[:, None]
    world_T_cam = np.linalg.inv(scene.cam_T_world[view])
    return x_cam @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]


def sample_surface(scene: SyntheticScene, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`n` world surface samples visible in at least one view, with world normals.

    Exact: points are cast rays at random sub-pixel positions. Returns points (n, 3) float32
    and normals (n, 3) float32 (unit, world frame, facing the view that sampled them).
    """
    rng = np.random.default_rng([seed, 12345])
    H, W = scene.hw
    N = scene.num_views
    per_view = np.bincount(rng.integers(0, N, n), minlength=N)
    pts, nrm = [], []
    for i in range(N):
        m = int(per_view[i])
        if m == 0:
            continue
        got_p, got_n = [], []
        need = m
        for _ in range(20):
            uv = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], size=(2 * need + 16, 2))
            d, n_cam, pid = cast_rays(scene.primitives, scene.K[i], scene.cam_T_world[i], uv)
            ok = pid >= 0
            got_p.append(_backproject(scene, i, uv[ok], d[ok]))
            got_n.append(n_cam[ok] @ scene.cam_T_world[i, :3, :3])
            need -= int(ok.sum())
            if need <= 0:
                break
        pts.append(np.concatenate(got_p)[:m])
        nrm.append(np.concatenate(got_n)[:m])
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(pts).astype(np.float32), np.concatenate(nrm).astype(np.float32)


def _project(scene: SyntheticScene, view: int, x_world: np.ndarray):
    """Pixel positions (P, 2) and camera depths (P,) of world points in `view`."""
    T = scene.cam_T_world[view]
    x_cam = x_world @ T[:3, :3].T + T[:3, 3]
    z = x_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = x_cam @ scene.K[view].T
        uv = p[:, :2] / p[:, 2:3]
    return uv, z


def _make_sparse(scene: SyntheticScene, m: int, rng: np.random.Generator) -> None:
    """Sparse points + per-view observations (exact visibility by ray casting), in place."""
    H, W = scene.hw
    N = scene.num_views
    # sample surface points from textured pixels of all views
    cand_p = []
    for i in range(N):
        uv = rng.uniform([0, 0], [W - 1, H - 1], size=(max(4, 2 * m // N + 1), 2))
        d, _, pid = cast_rays(scene.primitives, scene.K[i], scene.cam_T_world[i], uv)
        ok = pid >= 0
        cand_p.append(_backproject(scene, i, uv[ok], d[ok]))
    X = np.concatenate(cand_p) if cand_p else np.zeros((0, 3))
    vis = np.zeros((len(X), N), bool)
    uvs = np.zeros((len(X), N, 2))
    for i in range(N):
        uv, z = _project(scene, i, X)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        dz = cast_depth(scene, i, np.where(inside[:, None], uv, 0.0))
        vis[:, i] = inside & (np.abs(dz - z) <= 1e-4 * np.maximum(z, 1e-9) + 1e-6)
        uvs[:, i] = uv
    keep = np.flatnonzero(vis.sum(axis=1) >= 2)[:m]
    X, vis, uvs = X[keep], vis[keep], uvs[keep]
    scene.sparse_points = X
    scene.obs_ids = [np.flatnonzero(vis[:, i]).astype(np.int64) for i in range(N)]
    scene.obs_uv = [uvs[vis[:, i], i] for i in range(N)]
    colors = np.zeros((len(X), 3), np.uint8)
    first = vis.argmax(axis=1) if len(X) else np.zeros(0, np.int64)
    for i in range(N):
        sel = np.flatnonzero(first == i)
        if sel.size:
            px = np.round(uvs[sel, i]).astype(np.int64)
            colors[sel] = scene.images[i, px[:, 1], px[:, 0]]
    scene.sparse_colors = colors


def view_pairs(scene: SyntheticScene, num_sources: int = 10,
               min_angle_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Source views per view, best first, by shared sparse points (MVSNet/COLMAP-style rule).

    Score = number of shared sparse points, 0 (and dropped) when the 75th percentile of their
    triangulation angles is below `min_angle_deg`. Returns pairs (N, S) int64 (-1 padded) and
    scores (N, S) float64, S = min(num_sources, N - 1).
    """
    N = scene.num_views
    S = max(0, min(num_sources, N - 1))
    M = len(scene.sparse_points)
    vis = np.zeros((M, N), bool)
    for i in range(N):
        vis[scene.obs_ids[i], i] = True
    centers = camera_centers(scene.cam_T_world)
    pairs = np.full((N, S), -1, np.int64)
    scores = np.zeros((N, S))
    for i in range(N):
        sc = np.zeros(N)
        for j in range(N):
            if j == i:
                continue
            shared = np.flatnonzero(vis[:, i] & vis[:, j])
            if shared.size == 0:
                continue
            X = scene.sparse_points[shared]
            a = X - centers[i]
            b = X - centers[j]
            cos = np.einsum("pi,pi->p", a, b) / (
                np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
            ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            if np.percentile(ang, 75) >= min_angle_deg:
                sc[j] = shared.size
        order = [j for j in np.argsort(-sc, kind="stable") if sc[j] > 0][:S]
        pairs[i, : len(order)] = order
        scores[i, : len(order)] = sc[order]
    return pairs, scores


def make_tiled_scene(num_views: int, views_per_tile: int = 40, height: int = 30, width: int = 40,
                     spacing_m: float = 25.0, seed: int = 0, kind: str = "demo",
                     num_sparse_points: int = 1500) -> SyntheticScene:
    """A large scene of separate sites: one `make_scene(kind, views_per_tile, ...)` rendered
    once and repeated along world x every `spacing_m` metres (cameras, points and sparse
    tracks moved with it) until `num_views` views exist (the last site may have fewer).

    Memory and time grow with one site, not with `num_views` (rendering 2 000 views of one
    site at once needs gigabytes). Images of the same position in every site are identical;
    `primitives` describe site 0 only (cast_rays does not see the copies).
    """
    if num_views < 1 or views_per_tile < 1:
        raise ValueError("num_views >= 1 and views_per_tile >= 1 required")
    tile = make_scene(kind, num_views=min(views_per_tile, num_views), height=height, width=width,
                      seed=seed, num_sparse_points=num_sparse_points)
    n_tile = tile.num_views
    tiles = -(-num_views // n_tile)
    counts = [min(n_tile, num_views - t * n_tile) for t in range(tiles)]
    offsets = [np.array([t * spacing_m, 0.0, 0.0]) for t in range(tiles)]

    def cat(name: str) -> np.ndarray:
        a = getattr(tile, name)
        return np.concatenate([a[:c] for c in counts])

    cams = []
    for off, c in zip(offsets, counts):
        shift = np.eye(4)
        shift[:3, 3] = -off  # world point x + off -> x, then the tile's camera
        cams.append(tile.cam_T_world[:c] @ shift)
    m = len(tile.sparse_points)
    obs_ids, obs_uv, sparse = [], [], []
    for t, (off, c) in enumerate(zip(offsets, counts)):
        obs_ids += [ids + t * m for ids in tile.obs_ids[:c]]
        obs_uv += list(tile.obs_uv[:c])
        sparse.append(tile.sparse_points + off)
    return dataclasses.replace(
        tile,
        names=[f"{i:08d}.png" for i in range(num_views)],
        images=cat("images"), K=cat("K"), cam_T_world=np.concatenate(cams),
        depth=cat("depth"), normal=cat("normal"), primitive_id=cat("primitive_id"),
        points=np.concatenate([tile.points + off.astype(np.float32) for off in offsets]),
        point_normals=np.concatenate([tile.point_normals] * tiles),
        sparse_points=np.concatenate(sparse),
        sparse_colors=np.concatenate([tile.sparse_colors] * tiles),
        obs_ids=obs_ids, obs_uv=obs_uv, depth_ranges=cat("depth_ranges"),
        gains=cat("gains"), biases=cat("biases"),
    )
