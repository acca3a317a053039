"""Regions of interest, masks and meshes on the real scenes, with numbers and pictures.

temple: the middlebury temple with the spec defaults, once as it is and once with `roi: auto`;
    prints fused points inside / outside the temple's published bounding box (README of the data
    set, grown by 5 mm; outside is the black cloth and noise), PatchMatch pixels computed and
    times, then meshes the ROI cloud (`patchflow mesh`, its time and peak memory).
dtu24: dtu_scan24 with its object masks (`masks: {path: masks, threshold: 127}`) on a cluster of
    reference views, then the mesh of its cloud.
Pictures: <images>/<key>_fused.png (orbit views + input camera 0, benchmarks/render_clouds.py)
and <images>/<key>_mesh.png (the mesh's vertices shaded by their normals, same views).

    .venv/bin/python benchmarks/roi_mesh.py [--scenes temple,dtu24] [--work /tmp/patchflow_roi]
        [--images docs/images] [--dtu-refs 8] [--dtu-max-size 800] [--mesh-depth 9] [--preset none]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

DATA = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data"))
# middlebury_temple_sparse/README.md: the temple's tight bounding box (scene units = metres)
TEMPLE_BOX = (np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736]))
TEMPLE_MARGIN = 0.005


PRESET = "none"


def _spec(d: dict):
    from patchflow.service.job.spec import apply_preset, spec_from_dict

    spec = spec_from_dict(d, source="<roi_mesh>")
    return spec if PRESET == "none" else apply_preset(spec, PRESET)


def pixels(store, spec) -> tuple[int, int]:
    """(pixels PatchMatch computed, pixels of the stage maps) over every stage task."""
    from patchflow.service.job.plan import job_plan

    meta = store.read_scene()
    done = total = 0
    for k, views in enumerate(job_plan(spec, meta).stage_views):
        for v in views:
            rec = store.marker("maps", k, v) or {}
            h, w = store.map_array(k, v, "depth").shape
            total += h * w
            done += int(rec.get("pixels_computed", h * w))
    return done, total


def run(spec, label: str) -> dict:
    from patchflow.service.job.runner import run_job
    from patchflow.storage.store import JobStore

    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    summary = run_job(spec, progress=False).to_summary()
    wall = time.perf_counter() - t0
    store = JobStore.open(spec.output.store, read_only=True)
    done, total = pixels(store, spec)
    pts = np.concatenate([p for p, _, _ in store.iter_fused()]) if store.fused_count() else np.zeros((0, 3))
    res = {"label": label, "state": summary["state"], "wall_s": round(wall, 1), "timings": summary["timings"],
           "computed": summary["computed"], "fused_points": int(len(pts)), "ply": summary.get("ply"),
           "pixels_computed": done, "pixels_total": total, "load_1min": [round(load0, 1), round(os.getloadavg()[0], 1)]}
    marker = store.marker("scene") or {}
    if marker.get("roi"):
        res["roi"] = marker["roi"]["describe"]
    if marker.get("masks"):
        res["mask_kept_fraction"] = round(float(marker["masks"]["kept_fraction"]), 4)
    print(f"[{label}] {json.dumps({k: v for k, v in res.items() if k != 'timings'})}", flush=True)
    return res


def mesh(store_path: Path, depth: int) -> dict:
    """`patchflow mesh` in a subprocess: its wall time and peak resident memory (the child's)."""
    out = store_path.with_name(store_path.name.replace(".zarr", ".mesh.ply"))
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "patchflow", "mesh", str(store_path), "--out", str(out),
                        "--depth", str(depth), "--overwrite", "--json"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"patchflow mesh failed: {r.stderr}")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    res = json.loads(r.stdout)
    res.update(wall_s=round(wall, 1), child_peak_rss_mb=round(max(peak, before) / 1024, 1))
    from patchflow.storage.mesh_io import read_mesh_meta

    meta = read_mesh_meta(out)
    res["steps_s"] = meta.get("seconds")
    res["points_meshed"] = meta.get("points_meshed")
    print(f"[mesh {store_path.name}] {json.dumps(res)}", flush=True)
    return res


def mesh_picture(mesh_path: Path, store, out: Path, size=(480, 360), azimuths=(0.0, 60.0, 180.0)) -> str:
    """The mesh's vertices shaded by their normals (head light), orbit views + camera 0."""
    import open3d as o3d
    import render_clouds as rc

    from patchflow.pipeline.camera import scale_intrinsics
    from labels import ORBIT_COLUMNS, label_panel
    from real_scenes import save_png, view_up

    m = o3d.io.read_triangle_mesh(str(mesh_path))
    m.compute_vertex_normals()
    cloud = {"points": np.asarray(m.vertices, np.float32), "normals": np.asarray(m.vertex_normals, np.float32)}
    W, H = size
    up = view_up(store.read_scene(), cloud["points"])
    views = rc.orbit_views(cloud["points"], list(azimuths), 20.0, up, (H, W), front=rc.auto_front(cloud, store))
    tiles = [rc.render(cloud["points"], rc.shade(cloud, "normal", T), K, T, (H, W), point_px=1) for K, T in views]
    meta = store.read_scene()
    Hv, Wv = (int(x) for x in meta.sizes[0])
    s = H / Hv
    Kv = scale_intrinsics(meta.K[0], s, s)
    tiles.append(rc.render(cloud["points"], rc.shade(cloud, "normal", meta.cam_T_world[0]), Kv, meta.cam_T_world[0],
                           (H, int(round(Wv * s))), point_px=1))
    img, record = label_panel(np.concatenate(tiles, axis=1), list(ORBIT_COLUMNS), [t.shape[1] for t in tiles])
    save_png(out, img, labels=record)
    return str(out)


def temple(args) -> dict:
    from real_scenes import snapshot
    from patchflow.storage.store import JobStore

    base = {"name": "temple", "scene": {"type": "colmap", "path": str(DATA / "middlebury_temple_sparse")},
            "max_image_size_px": 640}
    out = {}
    for key, extra in (("temple_plain", {}), ("temple_roi", {"roi": "auto"})):
        spec = _spec({**base, **extra, "name": key, "output": {"store": str(args.work / f"{key}.zarr")}})
        res = run(spec, key)
        store = JobStore.open(spec.output.store, read_only=True)
        pts = np.concatenate([p for p, _, _ in store.iter_fused()])
        lo, hi = TEMPLE_BOX
        inside = np.all((pts >= lo - TEMPLE_MARGIN) & (pts <= hi + TEMPLE_MARGIN), axis=1)
        res["inside_temple_box"] = int(inside.sum())
        res["outside_temple_box"] = int((~inside).sum())
        res["picture"] = snapshot(Path(res["ply"]), store, args.images / f"{key}_fused.png")["png"]
        out[key] = res
        print(f"[{key}] inside the temple box {res['inside_temple_box']}, outside {res['outside_temple_box']}",
              flush=True)
    m = mesh(args.work / "temple_roi.zarr", args.mesh_depth)
    store = JobStore.open(args.work / "temple_roi.zarr", read_only=True)
    m["picture"] = mesh_picture(Path(m["mesh"]), store, args.images / "temple_mesh.png")
    out["temple_mesh"] = m
    return out


def dtu(args) -> dict:
    from real_scenes import cluster_refs, snapshot
    from patchflow.storage.store import JobStore

    d = {"name": "dtu24_masks", "scene": {"type": "colmap", "path": str(DATA / "dtu_scan24")},
         "max_image_size_px": args.dtu_max_size,
         "masks": {"path": str(DATA / "dtu_scan24" / "masks"), "threshold": 127},
         "output": {"store": str(args.work / "dtu24_masks.zarr")}}
    d["ref_views"] = cluster_refs(_spec(d), args.dtu_refs, 24)
    res = run(_spec(d), "dtu24_masks")
    store = JobStore.open(args.work / "dtu24_masks.zarr", read_only=True)
    res["picture"] = snapshot(Path(res["ply"]), store, args.images / "dtu24_masks_fused.png")["png"]
    m = mesh(args.work / "dtu24_masks.zarr", args.mesh_depth)
    m["picture"] = mesh_picture(Path(m["mesh"]), store, args.images / "dtu24_mesh.png")
    return {"dtu24_masks": res, "dtu24_mesh": m}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="temple,dtu24")
    ap.add_argument("--work", type=Path, default=Path("/tmp/patchflow_roi"))
    ap.add_argument("--images", type=Path, default=REPO / "docs" / "images")
    ap.add_argument("--dtu-refs", type=int, default=8)
    ap.add_argument("--dtu-max-size", type=int, default=800)
    ap.add_argument("--mesh-depth", type=int, default=9)
    ap.add_argument("--preset", default="none", help="none (spec defaults) or a preset name (fast, quality, ...)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    global PRESET
    PRESET = args.preset
    args.work = args.work.resolve()
    args.work.mkdir(parents=True, exist_ok=True)
    args.images.mkdir(parents=True, exist_ok=True)
    results = {"cpus": os.cpu_count()}
    for key in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        results.update({"temple": temple, "dtu24": dtu}[key](args))
    print(json.dumps(results, indent=2, default=str))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
