"""End-to-end run of patchflow on the real scenes, as a new user would do it, with pictures.

Per scene: job spec (the `patchflow spec` template, defaults or a preset, plus a working size
and reference views) -> `run_job` (embedded Ray, ncc or learned scorer, geometric consistency) -> fused PLY ->
orbit snapshot PNG (benchmarks/render_clouds.py) and, for a few views, colour-mapped depth
(raw final stage | after fusion filtering) and normal previews (storage/export.py), each with
its column titles drawn into the picture (benchmarks/labels.py; `labels.py compare` stacks an
ncc and a learned run's pictures into one labelled comparison). Prints
point counts, timings, machine load and where every file went. Stores stay outside the repo.

    .venv/bin/python benchmarks/real_scenes.py [--scenes temple,dtu24] [--work /tmp/patchflow_real]
        [--images docs/images] [--preset none|fast] [--scorer ncc|learned] [--dtu-refs 16]
        [--dtu-max-size 800] [--weights FILE --tag NAME] [--overwrite]

Scenes: temple, dino (Middlebury sparse rings, 640x480), fountain (Strecha fountain-P11 at
768x512), dtu24 (16 views of DTU scan24 at 800x600).

Also scores each run's final raw depth maps against the sparse SfM points their views observe
(relative depth error at the observation's pixel), the one geometry reference these scenes
ship, so `--scorer ncc` and `--scorer learned` runs compare on the same pixels.

Each spec is also written as <work>/<scene>.yaml, so `patchflow run <work>/<scene>.yaml`
reproduces (and, thanks to the store, resumes) the same job.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from labels import DEPTH_COLUMNS, NORMAL_COLUMNS, ORBIT_COLUMNS, label_panel  # noqa: E402

DATA = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data"))
MAX_PNG_BYTES = 300_000


def scene_config(key: str, dtu_refs: int, dtu_max_size: int) -> dict:
    """Scene folder, working size, reference views (image names or None = all), preview views
    (indices; for a subset, the seed view and two of its cluster)."""
    if key == "temple":
        return {"dir": "middlebury_temple_sparse", "max_size": 640, "refs": None, "previews": [0, 5, 11]}
    if key == "dino":
        return {"dir": "middlebury_dino_sparse", "max_size": 640, "refs": None, "previews": [0, 5, 11]}
    if key == "fountain":
        return {"dir": "strecha_fountain_p11", "max_size": 768, "refs": None, "previews": [0, 5, 10]}
    if key == "dtu24":
        return {"dir": "dtu_scan24", "max_size": dtu_max_size, "refs": dtu_refs, "seed_view": 24}
    raise SystemExit(f"unknown scene {key!r} (temple, dino, fountain, dtu24)")


def cluster_refs(spec, count: int, seed_view: int) -> list[str]:
    """`count` image names grown breadth-first from `seed_view` through the scene's source
    lists, so most reference views have their best sources among the references too (fusion
    checks each depth against the other references' maps: scattered references fuse little)."""
    from patchflow.service.scenes import read_scene

    meta = read_scene(spec).meta
    order, queue = [], [seed_view]
    while queue and len(order) < count:
        v = queue.pop(0)
        if v in order:
            continue
        order.append(v)
        queue.extend(j for j in meta.sources(v) if j not in order)
    return [meta.names[v] for v in sorted(order)]


def make_spec(key: str, cfg: dict, work: Path, preset: str, scorer: str = "ncc", weights: Path | None = None,
              tag: str = ""):
    """The `patchflow spec --preset` template for the scene, with size, reference views and, for
    scorer 'learned', the learned scorer with the shipped weights or `weights` (files and store
    then carry the suffix `_learned` or `_learned_<tag>`, so the runs of a scene sit side by side)."""
    from patchflow.service.job.spec import apply_preset, spec_from_dict, spec_to_yaml

    if scorer != "ncc":
        key = f"{key}_{scorer}" + (f"_{tag}" if tag else "")
    base = {"name": key, "scene": {"type": "colmap", "path": str(DATA / cfg["dir"])},
            "output": {"store": str(work / f"{key}.zarr")}}
    spec = spec_from_dict(base, source="<real_scenes>")
    if preset != "none":
        spec = apply_preset(spec, preset)
    d = spec.model_dump(mode="json")
    d["max_image_size_px"] = cfg["max_size"]
    d["patchmatch"].update(cfg.get("patchmatch", {}))
    d["patchmatch"]["scorer"] = scorer
    if weights is not None:
        d["learned_weights"] = str(weights.resolve())
    spec = spec_from_dict(d, source="<real_scenes>")
    if isinstance(cfg["refs"], int):
        d["ref_views"] = cluster_refs(spec, cfg["refs"], cfg["seed_view"])
        spec = spec_from_dict(d, source="<real_scenes>")
    path = work / f"{key}.yaml"
    path.write_text(f"# written by benchmarks/real_scenes.py (preset {preset})\n" + spec_to_yaml(spec))
    return spec, path


def save_png(path: Path, rgb: np.ndarray, max_bytes: int = MAX_PNG_BYTES,
             labels: dict | None = None) -> tuple[int, int]:
    """Write RGB uint8 as PNG, shrinking it until the file is under max_bytes; (W, H).
    labels: the record of labels.label_panel, stored in the PNG (so it is never labelled twice)."""
    from labels import write_labelled
    from patchflow.storage.export import write_png

    while True:
        if labels is None:
            write_png(path, rgb)
        else:
            write_labelled(path, rgb, labels)
        if path.stat().st_size <= max_bytes or max(rgb.shape[:2]) < 200:
            return rgb.shape[1], rgb.shape[0]
        rgb = cv2.resize(rgb, (rgb.shape[1] * 3 // 4, rgb.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA)


def view_up(meta, points: np.ndarray) -> np.ndarray:
    """World up for the orbit views. Cameras on a flat ring (Middlebury: images turned 90
    degrees, so the cameras' -y is no guide) give the ring's normal, on the cameras' side;
    otherwise minus the mean camera y axis (render_clouds.auto_up)."""
    R, t = meta.cam_T_world[:, :3, :3], meta.cam_T_world[:, :3, 3]
    centres = -np.einsum("nji,nj->ni", R, t)
    c = centres - centres.mean(0)
    _, sv, vt = np.linalg.svd(c, full_matrices=False)
    down = -meta.cam_T_world[:, 1, :3].mean(0)
    if len(centres) >= 6 and sv[2] < 0.15 * sv[1] and np.linalg.norm(down) < 0.5:
        up = vt[2]
        return up if (centres.mean(0) - np.median(points, 0)) @ up >= 0 else -up
    return down / max(np.linalg.norm(down), 1e-9)


def snapshot(ply: Path, store, out: Path, size=(480, 360), azimuths=(0.0, 60.0, 180.0)) -> dict:
    """Orbit views of the fused cloud (own colours) with render_clouds; returns points and file."""
    import render_clouds as rc

    cloud = rc.load_cloud(ply)
    n = len(cloud["points"])
    if n == 0:
        return {"points": 0, "png": None}
    W, H = size
    up = view_up(store.read_scene(), cloud["points"])
    views = rc.orbit_views(cloud["points"], list(azimuths), 20.0, up, (H, W), front=rc.auto_front(cloud, store))
    tiles = [rc.render(cloud["points"], rc.shade(cloud, "color", T), K, T, (H, W), point_px=1) for K, T in views]
    # the same cloud seen from input camera 0's position (what a user compares with the photo)
    meta = store.read_scene()
    v = 0
    Hv, Wv = (int(x) for x in meta.sizes[v])
    from patchflow.pipeline.camera import scale_intrinsics

    s = H / Hv
    Kv = scale_intrinsics(meta.K[v], s, s)
    cam = rc.render(cloud["points"], rc.shade(cloud, "color", meta.cam_T_world[v]), Kv, meta.cam_T_world[v],
                    (H, int(round(Wv * s))), point_px=1)
    img, record = label_panel(np.concatenate(tiles + [cam], axis=1), list(ORBIT_COLUMNS),
                              [t.shape[1] for t in tiles + [cam]])
    wh = save_png(out, img, labels=record)
    return {"points": n, "png": str(out), "png_wh": wh, "png_kb": round(out.stat().st_size / 1024)}


def camera_pixels(points: np.ndarray, cam_T_world: np.ndarray, K: np.ndarray):
    """(u, v, z) of world points (P, 3) in a camera: pixel coordinates in K's convention and
    camera depth (u, v meaningless where z <= 0)."""
    x = points @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = x[:, 2]
    zs = np.maximum(z, 1e-9)
    return K[0, 0] * x[:, 0] / zs + K[0, 2], K[1, 1] * x[:, 1] / zs + K[1, 2], z


def sparse_depth_range(meta, v: int, hw: tuple[int, int]) -> tuple[float, float] | None:
    """1st-99th percentile camera depth of the sparse points inside view v (the object's
    depths; the view's depth range prior is much wider and would flatten the colours)."""
    if meta.points3d is None or len(meta.points3d) == 0:
        return None
    u, vv, z = camera_pixels(meta.points3d, meta.cam_T_world[v], meta.K[v])
    H, W = (int(s) for s in meta.sizes[v])
    ok = (z > 0) & (u >= 0) & (u < W) & (vv >= 0) & (vv < H)
    if ok.sum() < 10:
        return None
    lo, hi = np.percentile(z[ok], [1, 99])
    return float(lo), float(hi)


def sparse_agreement(spec, store, views: list[int], stage: int) -> dict:
    """How well the final-stage raw depth maps of `views` agree with the sparse SfM points each
    view observes (the only geometry reference these scenes ship): |z_map - z_point| / z_point
    at the observation's pixel (map nearest-resized to the original image), pooled over views.
    The sparse points sit at the most distinctive pixels, so this scores matching where it is
    best determined, not completeness; it compares scorers on the same pixels."""
    from patchflow.service.scenes.colmap import read_colmap
    from patchflow.storage import export as ex

    if spec.scene.type != "colmap":  # MVSNet folders carry no sparse observations
        return {}
    meta = store.read_scene()
    raw = read_colmap(spec.scene, Path(spec.scene.path))
    if raw.points3d is None or len(raw.obs_view) == 0:
        return {}
    name_to_raw = {n: i for i, n in enumerate(raw.names)}
    rel = []
    for v in views:
        if not store.maps_done(stage, v) or meta.names[v] not in name_to_raw:
            continue
        rv = name_to_raw[meta.names[v]]
        pts = raw.points3d[raw.obs_point[raw.obs_view == rv]]
        Ho, Wo = (int(a) for a in meta.original_sizes[v])
        # RawScene.K puts the top-left pixel's centre at (0, 0)
        u, w, z = camera_pixels(pts, meta.cam_T_world[v], raw.K[rv])
        u, w = np.round(u).astype(int), np.round(w).astype(int)
        ok = (z > 0) & (u >= 0) & (u < Wo) & (w >= 0) & (w < Ho)
        d = ex.resize_nearest(np.asarray(store.map_array(stage, v, "depth")[...], np.float32), (Ho, Wo))
        zm = d[w[ok], u[ok]].astype(np.float64)
        zp = z[ok]
        rel.append(np.where(zm > 0, np.abs(zm - zp) / zp, np.inf))
    if not rel:
        return {}
    r = np.concatenate(rel)
    out = {"observations": int(r.size)}
    for tag, t in (("0.2", 0.002), ("0.5", 0.005), ("1", 0.01), ("2", 0.02)):
        out[f"within_{tag}pct"] = float(np.mean(r < t))
    out["median_rel"] = float(np.median(r))
    return out


def previews(store, spec, views: list[int], out_dir: Path, key: str) -> list[str]:
    """[photo | raw depth | depth kept by fusion] and [raw normal | fused normal] per view."""
    from patchflow.service.job.export import filtered_maps
    from patchflow.service.job.fusion_step import final_stage, fusion_options
    from patchflow.storage import export as ex

    meta = store.read_scene()
    stage = final_stage(spec)
    files = []
    for v in views:
        if not store.maps_done(stage, v):
            print(f"  view {v}: no stage {stage} maps, no preview", flush=True)
            continue
        raw_d = np.asarray(store.map_array(stage, v, "depth")[...], np.float32)
        raw_n = np.asarray(store.map_array(stage, v, "normal")[...], np.float32).transpose(1, 2, 0)
        f_d, f_n, keep, _ = filtered_maps(store, meta, v, stage, stage + 1, fusion_options(spec))
        h, w = raw_d.shape
        f_d = ex.resize_nearest(np.where(keep, f_d, 0).astype(np.float32), (h, w))
        f_n = ex.resize_nearest(np.where(keep[..., None], f_n.transpose(1, 2, 0), 0).astype(np.float32), (h, w))
        rng = sparse_depth_range(meta, v, (h, w))
        photo = cv2.resize(store.read_image(v), (w, h), interpolation=cv2.INTER_AREA)
        tiles = [photo, ex.depth_preview(raw_d, rng, colorbar=False), ex.depth_preview(f_d, rng)]
        depth_panel = label_panel(np.concatenate(tiles, axis=1), list(DEPTH_COLUMNS),
                                  [t.shape[1] for t in tiles])
        normal_panel = label_panel(np.concatenate([ex.normal_preview(raw_n), ex.normal_preview(f_n)], axis=1),
                                   list(NORMAL_COLUMNS))
        for kind, (panel, record) in (("depth", depth_panel), ("normal", normal_panel)):
            path = out_dir / f"{key}_{kind}_{v:02d}.png"
            save_png(path, panel, labels=record)
            files.append(str(path))
        print(f"  view {v} ({meta.names[v]}): map {w}x{h}, raw valid {np.mean(raw_d > 0):.0%}, "
              f"kept by fusion {keep.mean():.1%}, colour range (sparse points) {rng}", flush=True)
    return files


def run_scene(key: str, args) -> dict:
    from patchflow.service.job.runner import run_job
    from patchflow.storage.store import JobStore

    cfg = scene_config(key, args.dtu_refs, args.dtu_max_size)
    spec, spec_path = make_spec(key, cfg, args.work, args.preset, args.scorer, args.weights, args.tag)
    key = spec.name
    n_refs = len(spec.ref_views) if spec.ref_views else "all"
    print(f"[{key}] spec {spec_path}: {n_refs} reference views, max {spec.max_image_size_px} px, "
          f"scorer {spec.patchmatch.scorer}, geometric consistency {spec.patchmatch.geometric_consistency}",
          flush=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    summary = run_job(spec, progress=not args.no_progress, overwrite=args.overwrite).to_summary()
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    store = JobStore.open(spec.output.store, read_only=True)
    meta = store.read_scene()
    refs = summary.get("ref_views") or list(meta.ref_views)
    print(f"[{key}] {summary['state']} in {wall:.0f} s; timings {summary['timings']}; computed "
          f"{summary['computed']} skipped {summary['skipped']}", flush=True)
    res = {"scene": key, "spec": str(spec_path), "store": str(spec.output.store), "ply": summary.get("ply"),
           "state": summary["state"], "wall_s": round(wall, 1), "timings": summary["timings"],
           "computed": summary["computed"], "ref_views": len(refs), "working_hw": [int(x) for x in meta.sizes[0]],
           "final_map_hw": None, "load_before": [round(x, 1) for x in load0],
           "load_after": [round(x, 1) for x in load1], "cpus": os.cpu_count(),
           "fused_kernel": os.environ.get("PATCHFLOW_NO_CPU_EXTENSION", "") in ("", "0")}
    stage = len(spec.patchmatch.scales) - 1
    if refs and store.maps_done(stage, refs[0]):
        res["final_map_hw"] = list(store.map_array(stage, refs[0], "depth").shape)
    if summary.get("computed"):
        res["s_per_ref_view"] = round(wall / max(len(refs), 1), 1)
    res["sparse_agreement"] = sparse_agreement(spec, store, list(refs), stage)
    print(f"[{key}] final raw depth against the sparse points the views observe: {res['sparse_agreement']}",
          flush=True)
    args.images.mkdir(parents=True, exist_ok=True)
    if summary.get("ply"):
        snap = snapshot(Path(summary["ply"]), store, args.images / f"{key}_fused.png")
        res.update(snap)
        print(f"[{key}] {snap['points']} fused points in {summary['ply']} -> {snap['png']}", flush=True)
    pv = [v for v in cfg.get("previews", []) if v in refs]
    if not pv:  # a subset: its seed view and the first and last of the others
        seed = cfg.get("seed_view", refs[0])
        pv = sorted({seed if seed in refs else refs[0], refs[0], refs[-1]})
    res["previews"] = previews(store, spec, pv, args.images, key)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="temple,dtu24")
    ap.add_argument("--work", type=Path, default=Path("/tmp/patchflow_real"), help="specs, stores, PLYs")
    ap.add_argument("--images", type=Path, default=REPO / "docs" / "images", help="PNG snapshots")
    ap.add_argument("--preset", default="none", help="none (the spec defaults), fast, quality, paper or hr")
    ap.add_argument("--dtu-refs", type=int, default=16, help="dtu_scan24 reference views: a cluster grown from view 24 through its source lists")
    ap.add_argument("--dtu-max-size", type=int, default=800, help="dtu_scan24 working size, longest side px")
    ap.add_argument("--scorer", default="ncc", choices=["ncc", "learned"],
                    help="photometric scorer; 'learned' (shipped weights) names its files <scene>_learned*")
    ap.add_argument("--weights", type=Path, default=None,
                    help="weights file of the learned scorer (e.g. `patchflow adapt --out`); needs --tag")
    ap.add_argument("--tag", default="", help="with --weights: files are named <scene>_learned_<tag>*")
    ap.add_argument("--overwrite", action="store_true", help="recompute complete outputs")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--plain", action="store_true",
                    help="skip the fused C++ kernel (PATCHFLOW_NO_CPU_EXTENSION=1): its first use "
                    "compiles it, which takes minutes on a busy machine")
    args = ap.parse_args(argv)
    if args.weights is not None:
        if args.scorer != "learned" or not args.tag.isidentifier():
            ap.error("--weights needs --scorer learned and a --tag of letters, digits and _")
        if not args.weights.is_file():
            ap.error(f"--weights {args.weights}: no such file")
    if args.plain:
        os.environ["PATCHFLOW_NO_CPU_EXTENSION"] = "1"  # inherited by the local Ray workers
    args.work = args.work.resolve()
    if REPO in args.work.parents or args.work == REPO:
        raise SystemExit(f"--work {args.work} is inside the repository; use a folder outside it")
    args.work.mkdir(parents=True, exist_ok=True)
    from patchflow.pipeline import networks

    weights = args.weights or networks.WEIGHTS_DIR / networks.DEFAULT_WEIGHTS
    print(f"learned weights {weights}: {'present' if weights.is_file() else 'missing (no ncc vs learned comparison)'}")
    results = [run_scene(k, args) for k in args.scenes.split(",")]
    out = args.work / "real_scenes.json"
    out.write_text(json.dumps(results, indent=2, default=str))
    print(f"\nsummary ({out}):")
    for r in results:
        print(f"  {r['scene']:15s} {r.get('points', 0):>9} points  {r['ref_views']} refs  working {r['working_hw']} "
              f"final maps {r['final_map_hw']}  wall {r['wall_s']} s  ({r.get('s_per_ref_view', '-')} s/ref view)  "
              f"load {r['load_before'][0]}->{r['load_after'][0]} on {r['cpus']} cpus  ply {r['ply']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
