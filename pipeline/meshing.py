"""Surface meshing of a fused, oriented point cloud (screened Poisson) and uniform mesh sampling.

Owns `MeshOptions`, `poisson_mesh` (optional voxel downsampling, Open3D's screened Poisson
reconstruction, trimming of low-density vertices by a quantile, optional quadric
simplification, vertex colours) and `sample_mesh` (area-uniform points on triangles, for
evaluating a mesh like a cloud). Arrays in, arrays out: it never opens files (the service
writes the mesh, `storage/export.py` has the writers). Open3D is imported only here in
`pipeline/`.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from patchflow.pipeline.options import FrozenModel

log = logging.getLogger(__name__)

__all__ = ["MeshOptions", "Mesh", "poisson_mesh", "sample_mesh", "auto_voxel_size", "voxel_downsample"]


class MeshOptions(FrozenModel):
    """Screened Poisson meshing of the fused cloud (the job spec's `mesh` section)."""

    enabled: bool = Field(
        False, description="Mesh the fused cloud at the end of the job (`<store name>.mesh.ply`)."
    )
    depth: int = Field(
        9, ge=4, le=13,
        description="Octree depth of the Poisson solve: resolution 2^depth over the cloud's bounding "
        "cube (9: 512 cells across; each +1 roughly quadruples time and memory).",
    )
    density_quantile: float = Field(
        0.1, ge=0, lt=1,
        description="Remove the vertices whose Poisson density (samples supporting them) is below this "
        "quantile, with their triangles: trims the surface Poisson invents far from the points. 0 keeps all.",
    )
    target_triangles: int | None = Field(
        None, ge=100, le=100_000_000,
        description="Simplify to about this many triangles (quadric decimation); unset keeps the "
        "Poisson resolution.",
    )
    voxel_size_m: float | None = Field(
        None, gt=0,
        description="Voxel-downsample the cloud with this voxel edge (scene units) before meshing; "
        "unset downsamples only clouds above max_points, with the smallest power-of-two step of "
        "the cloud's extent / 4096 that brings them below it. The size used is in the mesh's metadata.",
    )
    max_points: int = Field(
        3_000_000, ge=1000, le=1_000_000_000,
        description="Clouds with more points are voxel-downsampled first (when voxel_size_m is unset).",
    )
    scale: float = Field(
        1.1, ge=1.0, le=4.0,
        description="Poisson's bounding cube is the cloud's bounding box times this factor.",
    )
    point_weight: float = Field(
        4.0, ge=0, le=100,
        description="Screening weight: how strongly the surface is pulled through the points (0: "
        "unscreened Poisson; Open3D's default is 4).",
    )
    num_threads: int = Field(0, ge=0, le=1024, description="Threads of the Poisson solve; 0 uses all cores.")


@dataclass
class Mesh:
    """A triangle mesh, world frame.

    vertices: (V, 3) float32; faces: (F, 3) int32 vertex indices (counter-clockwise seen from the
    side the normals face); vertex_normals: (V, 3) float32 unit or None; vertex_colors: (V, 3)
    uint8 RGB or None; meta: how it was made (voxel_size_m, points_in, points_meshed, depth,
    density threshold, seconds per step).
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def num_triangles(self) -> int:
        return int(len(self.faces))

    def area(self) -> float:
        v = self.vertices.astype(np.float64)
        f = self.faces
        return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def _o3d():
    import open3d as o3d  # noqa: PLC0415 - heavy import, only when meshing

    return o3d


def voxel_downsample(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None, voxel: float):
    """Mean point, normal (renormalised) and colour per occupied voxel of edge `voxel`.

    points, normals: (M, 3) float; colors: (M, 3) uint8 or None. Returns the same triple
    (float32, float32, uint8 | None), one row per voxel. Vectorised (one sort), no Open3D.
    """
    p = np.asarray(points, np.float64)
    lo = p.min(axis=0)
    key = np.floor((p - lo) / voxel).astype(np.int64)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv, cnt = np.unique(flat, return_inverse=True, return_counts=True)
    n = len(uniq)

    def mean(a):
        out = np.zeros((n, a.shape[1]))
        for c in range(a.shape[1]):
            out[:, c] = np.bincount(inv, weights=a[:, c], minlength=n)
        return out / cnt[:, None]

    pts = mean(p).astype(np.float32)
    nrm = mean(np.asarray(normals, np.float64))
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    col = None if colors is None else np.clip(np.rint(mean(np.asarray(colors, np.float64))), 0, 255).astype(np.uint8)
    return pts, nrm.astype(np.float32), col


def _voxel_count(points: np.ndarray, voxel: float) -> int:
    key = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    dims = key.max(axis=0) + 1
    return int(len(np.unique((key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2])))


def auto_voxel_size(points: np.ndarray, max_points: int) -> float | None:
    """None when the cloud has at most max_points, else the smallest voxel edge of the form
    extent / 4096 * 2^k whose voxel grid keeps at most max_points occupied voxels."""
    if len(points) <= max_points:
        return None
    p = np.asarray(points, np.float64)
    extent = float(np.max(np.ptp(p, axis=0)))
    voxel = max(extent, 1e-12) / 4096.0
    for _ in range(24):
        if _voxel_count(p, voxel) <= max_points:
            break
        voxel *= 2.0
    return voxel


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None,
                 options: MeshOptions | None = None) -> Mesh:
    """Screened Poisson surface of an oriented cloud.

    points: (M, 3) float32 world frame; normals: (M, 3) float32 unit, oriented outwards (towards
    the cameras that saw them, as patchflow's fused normals are); colors: (M, 3) uint8 RGB or None.
    Steps: voxel downsampling (options.voxel_size_m, or automatic above options.max_points),
    Poisson at options.depth, removal of vertices with density below the options.density_quantile
    quantile (and their faces), quadric decimation to options.target_triangles. Returns a Mesh
    whose meta records voxel_size_m (None when not downsampled) and the timings.
    """
    o3d = _o3d()
    options = options or MeshOptions()
    points = np.asarray(points, np.float32).reshape(-1, 3)
    normals = np.asarray(normals, np.float32).reshape(-1, 3)
    if len(points) != len(normals):
        raise ValueError(f"points {points.shape} and normals {normals.shape} differ in length")
    if colors is not None:
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        if len(colors) != len(points):
            raise ValueError(f"points {points.shape} and colors {colors.shape} differ in length")
    if len(points) < 16:
        raise ValueError(f"need at least 16 points to mesh, got {len(points)}")
    t0 = time.perf_counter()
    meta: dict = {"points_in": int(len(points)), "depth": int(options.depth),
                  "density_quantile": float(options.density_quantile)}
    voxel = options.voxel_size_m if options.voxel_size_m is not None else auto_voxel_size(points, options.max_points)
    if voxel is not None:
        points, normals, colors = voxel_downsample(points, normals, colors, float(voxel))
    meta["voxel_size_m"] = None if voxel is None else float(voxel)
    meta["points_meshed"] = int(len(points))
    t1 = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    threads = options.num_threads if options.num_threads > 0 else -1
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pcd, depth=int(options.depth), scale=float(options.scale), linear_fit=False,
        point_weight=float(options.point_weight), n_threads=threads)
    dens = np.asarray(dens)
    t2 = time.perf_counter()
    meta["triangles_poisson"] = int(len(mesh.triangles))
    if options.density_quantile > 0 and len(dens):
        thr = float(np.quantile(dens, options.density_quantile))
        mesh.remove_vertices_by_mask(dens < thr)
        meta["density_threshold"] = thr
    mesh.remove_unreferenced_vertices()
    if options.target_triangles is not None and len(mesh.triangles) > options.target_triangles:
        mesh = mesh.simplify_quadric_decimation(int(options.target_triangles))
        mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    t3 = time.perf_counter()
    meta["seconds"] = {"downsample": round(t1 - t0, 3), "poisson": round(t2 - t1, 3),
                       "trim_simplify": round(t3 - t2, 3), "total": round(t3 - t0, 3)}
    verts = np.asarray(mesh.vertices, np.float32)
    faces = np.asarray(mesh.triangles, np.int32)
    vn = np.asarray(mesh.vertex_normals, np.float32) if mesh.has_vertex_normals() else None
    vc = None
    if colors is not None and mesh.has_vertex_colors():
        vc = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    meta["triangles"] = int(len(faces))
    meta["vertices"] = int(len(verts))
    log.info("poisson mesh: %d points -> %d triangles in %.2f s (voxel %s)", meta["points_in"],
             meta["triangles"], t3 - t0, meta["voxel_size_m"])
    return Mesh(verts, faces, vn, vc, meta)


def sample_mesh(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n points (n, 3) float64 uniformly distributed over the mesh's area.

    vertices (V, 3), faces (F, 3) int. Triangles are drawn with probability proportional to
    their area, then a point uniformly inside each (square-root barycentric sampling).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        raise ValueError("the mesh has no triangles")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(area.sum())
    if not math.isfinite(total) or total <= 0:
        raise ValueError("the mesh has zero area")
    rng = np.random.default_rng(seed)
    tri = rng.choice(len(f), size=int(n), p=area / total)
    r1 = np.sqrt(rng.random(int(n)))[:, None]
    r2 = rng.random(int(n))[:, None]
    return (1 - r1) * a[tri] + r1 * (1 - r2) * b[tri] + r1 * r2 * c[tri]
