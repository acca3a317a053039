"""Region of interest: an oriented box in world units, its options, and what it does to a scene.

Owns `RoiOptions` (the job spec's `roi` section: an axis-aligned box, an oriented box, or `auto`,
a robust percentile box of the sparse points), the resolved `RoiBox`, and the numpy geometry
that applies it: which world points lie inside, each view's depth range clipped to the box, and
each view's pixels whose ray meets the box (the others are skipped by PatchMatch). No file
access; the service resolves the box at import and stores it with the cameras.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from patchflow.pipeline.options import FrozenModel

__all__ = ["RoiOptions", "RoiBox", "resolve_roi", "box_from_points", "clip_depth_ranges", "ray_box_mask"]

Vec3 = tuple[float, float, float]


class RoiOptions(FrozenModel):
    """Region of interest in world units: `type` box (min_xyz, max_xyz), oriented (center_xyz,
    half_extent_xyz, box_R_world) or auto (percentile box of the sparse points). In YAML,
    `roi: auto` is short for `roi: {type: auto}`."""

    type: Literal["box", "oriented", "auto"] = Field(
        ..., description="'box': axis-aligned min_xyz..max_xyz; 'oriented': center_xyz, "
        "half_extent_xyz and box_R_world; 'auto': from the sparse points (percentile, margin)."
    )
    min_xyz: Vec3 | None = Field(None, description="box: lower corner, world units.")
    max_xyz: Vec3 | None = Field(None, description="box: upper corner, world units.")
    center_xyz: Vec3 | None = Field(None, description="oriented: box centre, world units.")
    half_extent_xyz: Vec3 | None = Field(None, description="oriented: half edge lengths along the box axes, world units.")
    box_R_world: tuple[Vec3, Vec3, Vec3] | None = Field(
        None, description="oriented: rotation whose rows are the box axes in world coordinates "
        "(x_box = box_R_world (x_world - center)); unset is the identity."
    )
    percentile: float = Field(
        2.0, ge=0, le=25,
        description="auto: per axis, the box spans the sparse points' percentile..(100 - percentile) "
        "(drops stray points), before the margin.",
    )
    margin: float = Field(
        0.1, ge=0, le=5,
        description="auto: each side grows by this fraction of the box's extent along that axis.",
    )
    skip_outside_pixels: bool = Field(
        True, description="Skip (give no depth to) the pixels whose viewing ray misses the box; "
        "this is what makes PatchMatch faster with a ROI. Fusion drops points outside either way.",
    )

    @model_validator(mode="before")
    @classmethod
    def _short_forms(cls, v):
        if isinstance(v, str):
            if v.strip().lower() == "auto":
                return {"type": "auto"}
            raise ValueError(f"roi must be 'auto' or a mapping, got {v!r}")
        if isinstance(v, dict) and "type" not in v:
            if "min_xyz" in v or "max_xyz" in v:
                return {**v, "type": "box"}
            if "center_xyz" in v:
                return {**v, "type": "oriented"}
        return v

    @model_validator(mode="after")
    def _check(self) -> "RoiOptions":
        def finite(name, vec):
            if vec is not None and not all(math.isfinite(x) for x in vec):
                raise ValueError(f"roi {name} must be finite, got {vec}")

        for name in ("min_xyz", "max_xyz", "center_xyz", "half_extent_xyz"):
            finite(name, getattr(self, name))
        if self.type == "box":
            if self.min_xyz is None or self.max_xyz is None:
                raise ValueError("roi type 'box' needs min_xyz and max_xyz")
            if any(a >= b for a, b in zip(self.min_xyz, self.max_xyz)):
                raise ValueError(f"roi min_xyz must be below max_xyz on every axis, got {self.min_xyz} / {self.max_xyz}")
        elif self.type == "oriented":
            if self.center_xyz is None or self.half_extent_xyz is None:
                raise ValueError("roi type 'oriented' needs center_xyz and half_extent_xyz")
            if any(h <= 0 for h in self.half_extent_xyz):
                raise ValueError(f"roi half_extent_xyz must be positive, got {self.half_extent_xyz}")
            if self.box_R_world is not None:
                R = np.asarray(self.box_R_world, np.float64)
                if not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
                    raise ValueError("roi box_R_world must be a rotation matrix (orthonormal rows, det +1)")
        return self


@dataclass(frozen=True)
class RoiBox:
    """An oriented box: center (3,) world, half (3,) half extents, box_R_world (3, 3) rows = box
    axes in world coordinates. Points x_world are inside when |box_R_world (x - center)| <= half."""

    center: np.ndarray
    half: np.ndarray
    box_R_world: np.ndarray

    def to_dict(self) -> dict:
        return {"center_xyz": [float(x) for x in self.center], "half_extent_xyz": [float(x) for x in self.half],
                "box_R_world": [[float(x) for x in row] for row in self.box_R_world]}

    @classmethod
    def from_dict(cls, d: dict) -> "RoiBox":
        return cls(np.asarray(d["center_xyz"], np.float64), np.asarray(d["half_extent_xyz"], np.float64),
                   np.asarray(d.get("box_R_world", np.eye(3)), np.float64))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(M,) bool: which of the world points (M, 3) lie inside (boundary included)."""
        p = (np.asarray(points, np.float64) - self.center) @ self.box_R_world.T
        return np.all(np.abs(p) <= self.half, axis=1)

    def corners(self) -> np.ndarray:
        """(8, 3) world corners."""
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
        return self.center + (s * self.half) @ self.box_R_world

    def describe(self) -> str:
        lo = self.corners().min(axis=0)
        hi = self.corners().max(axis=0)
        axis_aligned = np.allclose(self.box_R_world, np.eye(3))
        kind = "axis-aligned" if axis_aligned else "oriented"
        size = 2 * self.half
        return (f"{kind} box, centre ({', '.join(f'{x:.4g}' for x in self.center)}), size "
                f"{' x '.join(f'{x:.4g}' for x in size)}; world bounds ({', '.join(f'{x:.4g}' for x in lo)})"
                f"..({', '.join(f'{x:.4g}' for x in hi)})")


def box_from_points(points: np.ndarray, percentile: float = 2.0, margin: float = 0.1) -> RoiBox:
    """Axis-aligned box over the percentile..(100 - percentile) range of points (P, 3) per axis,
    grown by `margin` x extent on each side. Raises ValueError with fewer than 4 points."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 4:
        raise ValueError(f"an automatic region of interest needs sparse points, the scene has {len(p)}")
    lo = np.percentile(p, percentile, axis=0)
    hi = np.percentile(p, 100.0 - percentile, axis=0)
    ext = np.maximum(hi - lo, 1e-9 * max(1.0, float(np.abs(p).max())))
    lo, hi = lo - margin * ext, hi + margin * ext
    return RoiBox((lo + hi) / 2, (hi - lo) / 2, np.eye(3))


def resolve_roi(options: RoiOptions, points3d: np.ndarray | None) -> RoiBox:
    """The box an RoiOptions describes (auto: from points3d (P, 3), ValueError without them)."""
    if options.type == "box":
        lo = np.asarray(options.min_xyz, np.float64)
        hi = np.asarray(options.max_xyz, np.float64)
        return RoiBox((lo + hi) / 2, (hi - lo) / 2, np.eye(3))
    if options.type == "oriented":
        R = np.eye(3) if options.box_R_world is None else np.asarray(options.box_R_world, np.float64)
        return RoiBox(np.asarray(options.center_xyz, np.float64), np.asarray(options.half_extent_xyz, np.float64), R)
    if points3d is None:
        raise ValueError("roi: auto needs the scene's sparse points, and this scene has none")
    return box_from_points(points3d, options.percentile, options.margin)


def clip_depth_ranges(box: RoiBox, cam_T_world: np.ndarray, depth_ranges: np.ndarray) -> np.ndarray:
    """(N, 2) depth ranges clipped to the camera depths the box covers in each view.

    cam_T_world (N, 4, 4) world-to-camera; depth_ranges (N, 2) (min, max) camera z. A view whose
    camera sits inside the box (or whose box corners lie partly behind it) keeps its min; a view
    whose range and the box's do not overlap gets the box's range (the box wins).
    """
    c = box.corners()
    out = np.asarray(depth_ranges, np.float64).copy()
    for i, T in enumerate(np.asarray(cam_T_world, np.float64)):
        z = c @ T[2, :3] + T[2, 3]
        zmax = float(z.max())
        if zmax <= 0:
            continue  # box behind the camera: nothing sensible to clip to
        zmin = float(z.min())
        lo, hi = float(out[i, 0]), float(out[i, 1])
        new_lo = lo if zmin <= 0 else max(lo, zmin)
        new_hi = min(hi, zmax)
        if new_lo >= new_hi:
            new_lo, new_hi = (max(zmin, 1e-3 * zmax), zmax)
        out[i] = (new_lo, new_hi)
    return out


def ray_box_mask(box: RoiBox, K: np.ndarray, cam_T_world: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: pixels (centre convention (0, 0)) whose viewing ray meets the box in front
    of the camera. K (3, 3) intrinsics at (H, W); cam_T_world (4, 4)."""
    H, W = int(hw[0]), int(hw[1])
    T = np.asarray(cam_T_world, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    d_world = R.T @ (np.linalg.inv(np.asarray(K, np.float64)) @ pix)  # 3 x HW
    o = box.box_R_world @ (C - box.center)  # ray origin in the box frame
    d = box.box_R_world @ d_world
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-box.half[:, None] - o[:, None]) * inv
        t2 = (box.half[:, None] - o[:, None]) * inv
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    # rays parallel to a slab: inside it for all t (nan -> ignore) or never
    par = d == 0
    inside_slab = np.abs(o) <= box.half
    tmin = np.where(par, np.where(inside_slab[:, None], -np.inf, np.inf), tmin)
    tmax = np.where(par, np.where(inside_slab[:, None], np.inf, -np.inf), tmax)
    enter = tmin.max(axis=0)
    leave = tmax.min(axis=0)
    return ((leave >= np.maximum(enter, 0.0)) & (leave > 0)).reshape(H, W)
