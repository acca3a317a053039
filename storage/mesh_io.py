"""Mesh files: binary PLY and OBJ writers (with patchflow's metadata) and a reader for eval.

Owns the on-disk form of a mesh: a binary little-endian PLY with float32 x/y/z, nx/ny/nz,
uint8 red/green/blue per vertex and `list uchar int vertex_indices` per face (opens in
MeshLab, CloudCompare, Open3D, Blender), or a Wavefront OBJ with `v x y z r g b` vertex
colours. The mesh's metadata (voxel size, counts, options) goes into header comments
(`comment patchflow <key> <json value>`) and a `<mesh>.json` sidecar. Files appear under
their name only when complete (written as `<name>.part`, then renamed).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = ["write_mesh_ply", "write_mesh_obj", "write_mesh", "read_mesh", "read_mesh_meta", "mesh_sidecar"]


def _comments(meta: dict | None) -> list[str]:
    out = []
    for k, v in (meta or {}).items():
        text = json.dumps(v, separators=(",", ":"), sort_keys=True)
        out.append(f"patchflow {k} {text}".replace("\n", " "))
    return out


def _check(vertices, faces, normals, colors):
    v = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype="<i4").reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices out of range [0, {len(v)})")
    n = None if normals is None else np.ascontiguousarray(normals, dtype="<f4").reshape(-1, 3)
    c = None if colors is None else np.ascontiguousarray(colors, dtype=np.uint8).reshape(-1, 3)
    for name, a in (("normals", n), ("colors", c)):
        if a is not None and len(a) != len(v):
            raise ValueError(f"{name} has {len(a)} rows for {len(v)} vertices")
    return v, f, n, c


def mesh_sidecar(path: str | os.PathLike) -> Path:
    """The JSON file next to a mesh that holds its metadata: `<mesh file>.json`."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def _finish(tmp: Path, path: Path, meta: dict | None) -> Path:
    os.replace(tmp, path)
    if meta is not None:
        side = mesh_sidecar(path)
        t = side.with_name(side.name + ".part")
        t.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        os.replace(t, side)
    return path


def write_mesh_ply(path: str | os.PathLike, vertices, faces, normals=None, colors=None,
                   meta: dict | None = None) -> Path:
    """Binary little-endian PLY of a triangle mesh.

    vertices (V, 3) float32 world frame; faces (F, 3) int32; normals (V, 3) float32 or None;
    colors (V, 3) uint8 RGB or None; meta: written as header comments and the JSON sidecar.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    v, f, n, c = _check(vertices, faces, normals, colors)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if n is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if c is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if n is not None:
        vert["nx"], vert["ny"], vert["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if c is not None:
        vert["red"], vert["green"], vert["blue"] = c[:, 0], c[:, 1], c[:, 2]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    head = ["ply", "format binary_little_endian 1.0", "comment written by patchflow"]
    head += [f"comment {line}" for line in _comments(meta)]
    head.append(f"element vertex {len(v)}")
    types = {"<f4": "float", "u1": "uchar"}
    head += [f"property {types[t]} {name}" for name, t in fields]
    head += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())
    return _finish(tmp, path, meta)


def write_mesh_obj(path: str | os.PathLike, vertices, faces, normals=None, colors=None,
                   meta: dict | None = None) -> Path:
    """Wavefront OBJ of a triangle mesh: `v x y z [r g b]` (colours in [0, 1]), `vn`, and
    1-based `f a//a b//b c//c` (or `f a b c` without normals); meta as `#` comments + sidecar."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    v, f, n, c = _check(vertices, faces, normals, colors)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "w", encoding="ascii") as fh:
        fh.write("# written by patchflow\n")
        for line in _comments(meta):
            fh.write(f"# {line}\n")
        if c is not None:
            block = np.hstack([v.astype(np.float64), c.astype(np.float64) / 255.0])
            np.savetxt(fh, block, fmt="v %.7g %.7g %.7g %.4f %.4f %.4f")
        else:
            np.savetxt(fh, v, fmt="v %.7g %.7g %.7g")
        if n is not None:
            np.savetxt(fh, n, fmt="vn %.5f %.5f %.5f")
        f1 = f.astype(np.int64) + 1
        if n is not None:
            np.savetxt(fh, np.repeat(f1, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(fh, f1, fmt="f %d %d %d")
    return _finish(tmp, path, meta)


def write_mesh(path: str | os.PathLike, mesh, meta: dict | None = None) -> Path:
    """Write a `pipeline.meshing.Mesh` as PLY or OBJ by the path's suffix (.ply / .obj)."""
    suffix = Path(path).suffix.lower()
    writer = {".ply": write_mesh_ply, ".obj": write_mesh_obj}.get(suffix)
    if writer is None:
        raise ValueError(f"{path}: mesh files end in .ply or .obj")
    return writer(path, mesh.vertices, mesh.faces, mesh.vertex_normals, mesh.vertex_colors,
                  meta=mesh.meta if meta is None else meta)


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a PLY/OBJ/OFF/STL/GLB mesh via Open3D.

    Raises ValueError when the file holds no triangles (a point cloud, say)."""
    import open3d as o3d  # noqa: PLC0415 - heavy import, only to read meshes other than our PLY/OBJ

    m = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(m.vertices, np.float64)
    f = np.asarray(m.triangles, np.int64)
    if len(f) == 0:
        raise ValueError(f"{path}: no triangles (not a mesh)")
    return v, f


def read_mesh_meta(path: str | os.PathLike) -> dict:
    """The metadata patchflow wrote with a mesh (its JSON sidecar, else its PLY header
    comments); {} when there is none."""
    side = mesh_sidecar(path)
    if side.is_file():
        try:
            return json.loads(side.read_text())
        except ValueError:
            pass
    out: dict = {}
    p = Path(path)
    if p.suffix.lower() != ".ply" or not p.is_file():
        return out
    with open(p, "rb") as fh:
        for _ in range(256):
            line = fh.readline().decode("ascii", "replace").strip()
            if not line or line == "end_header":
                break
            if line.startswith("comment patchflow "):
                _, _, key, *rest = line.split(" ", 3)
                try:
                    out[key] = json.loads(rest[0]) if rest else None
                except ValueError:
                    out[key] = rest[0] if rest else None
    return out
