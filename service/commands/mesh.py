"""Mesh a job's fused cloud: screened Poisson (Open3D), density trimming, optional simplification.

  patchflow mesh out/job.zarr --out out/job.mesh.ply
  patchflow mesh out/job.zarr --out out/job.obj --depth 10 --density-quantile 0.1 --target-triangles 200000
  patchflow mesh out/job.zarr --obj                 (writes out/job.mesh.obj)

Options not given come from the job spec's `mesh` section (its defaults when the job has
none). The mesh is a binary PLY (x y z nx ny nz red green blue, triangle faces) or an OBJ with
vertex colours; its metadata (voxel size used, counts, options, seconds, peak memory) is in
the header comments and in `<mesh>.json`. Clouds above `mesh.max_points` points are
voxel-downsampled first. A mesh already written for the same cloud and options is kept
unless --overwrite. Read-only on the store.
"""
from __future__ import annotations

import argparse
import json


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", help="job store directory (the spec's output.store), fused parts complete")
    parser.add_argument("--out", help="mesh file (.ply or .obj); default <store name>.mesh.ply next to the store")
    parser.add_argument("--obj", action="store_true", help="write OBJ (default name <store name>.mesh.obj)")
    parser.add_argument("--depth", type=int, help="Poisson octree depth (spec mesh.depth, default 9)")
    parser.add_argument("--density-quantile", type=float,
                        help="trim vertices below this density quantile (mesh.density_quantile, default 0.05)")
    parser.add_argument("--target-triangles", type=int, help="simplify to about this many triangles")
    parser.add_argument("--voxel-size-m", type=float, help="voxel-downsample with this voxel edge first, scene units")
    parser.add_argument("--overwrite", action="store_true", help="rewrite an existing mesh")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pydantic import ValidationError

    from patchflow.pipeline.meshing import MeshOptions
    from patchflow.service.errors import PatchflowInputError
    from patchflow.service.job.mesh_step import default_mesh_path, mesh_options_of, mesh_step
    from patchflow.storage.store import JobStore

    store = JobStore.open(args.store, read_only=True)
    base = mesh_options_of(store)
    update = {k: v for k, v in {"depth": args.depth, "density_quantile": args.density_quantile,
                                "target_triangles": args.target_triangles,
                                "voxel_size_m": args.voxel_size_m}.items() if v is not None}
    try:
        options = MeshOptions.model_validate({**base.model_dump(), **update})
    except ValidationError as err:
        e = err.errors()[0]
        field = "--" + str(e["loc"][0]).replace("_", "-") if e.get("loc") else None
        raise PatchflowInputError(e.get("msg", "invalid value"), field=field) from None
    out = Path(args.out) if args.out else default_mesh_path(store, obj=args.obj)
    if args.obj and out.suffix.lower() != ".obj":
        raise PatchflowInputError("--obj writes an .obj file; give --out with .obj or leave it out",
                                  field="--out")
    res = mesh_step(store, options, out=out, overwrite=args.overwrite)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        state = "written" if res["computed"] else "up to date (kept)"
        print(f"mesh {res['mesh']}: {res.get('triangles')} triangles, {res.get('vertices')} vertices, {state}")
        if res.get("voxel_size_m"):
            print(f"  cloud voxel-downsampled with voxel {res['voxel_size_m']:.6g} before meshing")
        if res.get("seconds") is not None:
            print(f"  {res['seconds']:.2f} s, peak memory {res.get('peak_rss_mb')} MB")
    return 0
