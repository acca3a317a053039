"""Mesh step: screened Poisson surface of a job's fused cloud, written beside the store.

Reads every complete fused part of the store, calls `pipeline.meshing.poisson_mesh` and writes
`<store name>.mesh.ply` (or a given path; `.obj` on request) with its metadata in the header
comments and a `<mesh>.json` sidecar (voxel size used, counts, options, seconds, peak memory).
Resumable like the other steps: a mesh whose sidecar names the same fused point count and
options is kept unless `overwrite`. Runs in the driver after fusion (`service/job/runner.py`) or
from `patchflow mesh`.
"""
from __future__ import annotations

import json
import logging
import resource
import sys
import time
from pathlib import Path

import numpy as np

from patchflow.pipeline.meshing import MeshOptions, poisson_mesh
from patchflow.service.errors import PatchflowInputError
from patchflow.storage.mesh_io import mesh_sidecar, write_mesh

log = logging.getLogger(__name__)

__all__ = ["default_mesh_path", "mesh_options_of", "mesh_step", "read_fused_cloud"]


def default_mesh_path(store, obj: bool = False) -> Path:
    """`<store name without .zarr>.mesh.ply` (or .obj) next to the store."""
    p = Path(store.path)
    stem = p.name[:-5] if p.name.endswith(".zarr") else p.name
    return p.with_name(f"{stem}.mesh.{'obj' if obj else 'ply'}")


def mesh_options_of(store) -> MeshOptions:
    """The `mesh` section of the store's job spec (defaults when the job has none)."""
    try:
        d = json.loads(store.job_json or "{}").get("mesh") or {}
        return MeshOptions.model_validate(d)
    except (ValueError, TypeError):
        return MeshOptions()


def read_fused_cloud(store) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All fused parts concatenated: points (M, 3) float32, normals (M, 3) float32, colors
    (M, 3) uint8."""
    pts, nrm, col = [], [], []
    for p, n, c in store.iter_fused():
        pts.append(np.asarray(p, np.float32))
        nrm.append(np.asarray(n, np.float32))
        col.append(np.asarray(c, np.uint8))
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(col)


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def mesh_step(store, options: MeshOptions | None = None, out: str | Path | None = None,
              overwrite: bool = False) -> dict:
    """Mesh the store's fused cloud; returns {'mesh': path, 'computed', 'triangles', 'vertices',
    'voxel_size_m', 'seconds', 'peak_rss_mb'}.

    options: default the job spec's `mesh` section. out: a .ply or .obj path (default
    `default_mesh_path(store)`). Raises PatchflowInputError when the store has no fused cloud
    (or too few points to mesh).
    """
    options = options or mesh_options_of(store)
    path = Path(out) if out is not None else default_mesh_path(store)
    if path.suffix.lower() not in (".ply", ".obj"):
        raise PatchflowInputError("the mesh file must end in .ply or .obj", path=str(path), field="--out")
    count = int(store.fused_count())
    opts_json = options.model_dump(mode="json")
    side = mesh_sidecar(path)
    if not overwrite and path.is_file() and side.is_file():
        try:
            meta = json.loads(side.read_text())
            if meta.get("fused_points") == count and meta.get("options") == opts_json:
                return {"mesh": str(path), "computed": False, **{k: meta.get(k) for k in
                        ("triangles", "vertices", "voxel_size_m")}}
        except ValueError:
            pass
    if count == 0:
        raise PatchflowInputError("the store has no fused points to mesh (run the job to the end first)",
                                  path=str(store.path))
    t0 = time.perf_counter()
    points, normals, colors = read_fused_cloud(store)
    t_read = time.perf_counter() - t0
    try:
        mesh = poisson_mesh(points, normals, colors, options)
    except ValueError as err:
        raise PatchflowInputError(f"cannot mesh the fused cloud: {err}", path=str(store.path)) from None
    del points, normals, colors
    meta = dict(mesh.meta)
    meta["seconds"] = {**meta.get("seconds", {}), "read": round(t_read, 3)}
    meta.update(fused_points=count, options=opts_json, store=str(store.path),
                peak_rss_mb=round(_peak_rss_mb(), 1))
    write_mesh(path, mesh, meta=meta)
    seconds = time.perf_counter() - t0
    log.info("mesh %s: %d triangles, %.2f s", path, mesh.num_triangles, seconds)
    return {"mesh": str(path), "computed": True, "triangles": mesh.num_triangles,
            "vertices": int(len(mesh.vertices)), "voxel_size_m": meta.get("voxel_size_m"),
            "seconds": round(seconds, 3), "peak_rss_mb": meta["peak_rss_mb"]}
