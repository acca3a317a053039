"""Export a job store: fused PLY, per-view depth/normal maps (.npy, .pfm, COLMAP .bin) before
and after fusion filtering, and PNG previews.

Layout of --out DIR (stem = image file name without extension; maps at the ORIGINAL image
resolution, float32, scene units, 0 where no depth; normals (H, W, 3), camera frame):
  fused.ply                                   binary PLY: x y z nx ny nz red green blue
  depth/<stem>.npy|.pfm, normal/<stem>.npy|.pfm          filtered: the pixels fusion kept
                                (geometric mask: enough agreeing views; photometric mask: cost
                                confidence >= fusion.min_cost_confidence)
  depth_raw/<stem>.npy|.pfm, normal_raw/<stem>.npy|.pfm  final PatchMatch stage, unfiltered
  confidence/<stem>.npy|.pfm    per-pixel confidence in [0, 1] (final cost x geometric agreement,
                                as fusion stored it; only for views fused by the job)
  colmap/  COLMAP dense workspace: images/, sparse/ (text, PINHOLE), stereo/fusion.cfg,
           stereo/{depth,normal}_maps/<name>.{photometric,geometric}.bin (raw, filtered)
  preview/<stem>_depth.png, <stem>_depth_raw.png, <stem>_normal.png   colours span the 2nd-98th
           percentile of each map's valid depths (or --depth-range LO,HI); the colour bar shows it
Example: patchflow export out/job.zarr --out out/export --formats ply,npy,png
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from service.errors import PatchflowInputError

FORMATS = ("ply", "npy", "pfm", "bin", "png")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", help="job store directory (the spec's output.store)")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--formats", default=",".join(FORMATS),
                        help=f"comma-separated subset of {','.join(FORMATS)} (default: all)")
    parser.add_argument("--views", default=None,
                        help="comma-separated view indices to export maps of (default: every view with maps)")
    parser.add_argument("--stage", type=int, default=None, help="stage whose maps to export (default: the final one)")
    parser.add_argument("--depth-range", metavar="LO,HI", default=None,
                        help="depth range (scene units) the PNG previews colour over (default: the "
                        "2nd-98th percentile of each map's valid depths)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_formats(text: str) -> list[str]:
    fmts = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    bad = [f for f in fmts if f not in FORMATS]
    if bad or not fmts:
        raise PatchflowInputError(f"unknown format(s) {bad or text!r}; choose from {','.join(FORMATS)}",
                                  field="--formats")
    return fmts


def _job_settings(store):
    """(number of stages, FusionOptions) from the store's job JSON."""
    from pipeline.options import FusionOptions, PatchMatchOptions

    try:
        d = json.loads(store.job_json or "{}")
    except ValueError:
        d = {}
    try:
        from service.spec import spec_from_dict

        spec = spec_from_dict(d, source=f"{store.path} (job_json)")
        return len(spec.patchmatch.scales), spec.fusion
    except Exception:  # noqa: BLE001 - a store written by another version: fall back to raw fields
        pm = d.get("patchmatch") or {}
        scales = pm.get("scales") or PatchMatchOptions().scales
        try:
            fusion = FusionOptions(**(d.get("fusion") or {}))
        except Exception:  # noqa: BLE001
            fusion = FusionOptions()
        return len(scales), fusion


def _stem(name: str) -> Path:
    return Path(name).with_suffix("")


def export_store(store, out: str | Path, formats: list[str], views: list[int] | None = None,
                 stage: int | None = None, progress: bool = True,
                 depth_range: tuple[float, float] | None = None) -> dict:
    """Write the exports of `store` into `out`; returns a summary (files per format, points).

    depth_range: (lo, hi) the depth previews colour over; None uses each map's 2nd-98th
    percentile of valid depths (the view's search range is wider than the object).
    """
    from service.fusion_step import write_ply
    from storage import export as ex

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    num_stages, fusion_opts = _job_settings(store)
    stage = num_stages - 1 if stage is None else int(stage)
    summary: dict = {"out": str(out), "stage": stage, "files": {f: 0 for f in formats}}
    if "ply" in formats:
        if store.fused_parts():
            res = write_ply(store, out / "fused.ply")
            summary["points"] = res["points"]
            summary["files"]["ply"] = 1
        else:
            print(f"warning: {store.path} has no fused parts yet; no fused.ply written", file=sys.stderr)
    map_formats = [f for f in formats if f != "ply"]
    if not map_formats:
        return summary
    if not store.scene_done():
        raise PatchflowInputError("the store has no scene yet (cameras not imported)", path=str(store.path))
    meta = store.read_scene()
    if views is None:
        views = [v for v in range(meta.num_views) if store.maps_done(stage, v)]
    else:
        missing = [v for v in views if not (0 <= v < meta.num_views and store.maps_done(stage, v))]
        if missing:
            raise PatchflowInputError(f"views {missing} have no stage {stage} maps", field="--views")
    if not views:
        print(f"warning: no view has stage {stage} maps; no maps exported", file=sys.stderr)
        return summary
    colmap = out / "colmap"
    if "bin" in formats:
        from pipeline.camera import scale_intrinsics

        sizes = np.asarray(meta.original_sizes)
        K_orig = np.stack([scale_intrinsics(meta.K[i], sizes[i][1] / meta.sizes[i][1], sizes[i][0] / meta.sizes[i][0])
                           for i in range(meta.num_views)])
        tie_points = _tie_points(store, meta)
        observations = [(np.zeros(0, np.int64), np.zeros((0, 2)))] * meta.num_views
    iterator = views
    if progress:
        from tqdm import tqdm

        iterator = tqdm(views, desc="export", unit="view", file=sys.stderr)
    count = summary["files"]
    density: dict[str, list[float]] = {"raw": [], "filtered": []}
    for v in iterator:
        name = meta.names[v]
        stem = _stem(name)
        Ho, Wo = (int(x) for x in meta.original_sizes[v])
        raw_d = np.asarray(store.map_array(stage, v, "depth")[...], dtype=np.float32)
        raw_n = np.asarray(store.map_array(stage, v, "normal")[...], dtype=np.float32).transpose(1, 2, 0)
        f_d, f_n, keep, conf = filtered_maps(store, meta, v, stage, num_stages, fusion_opts)
        density["raw"].append(float(np.mean(raw_d > 0)))
        density["filtered"].append(float(np.mean(keep & (f_d > 0))))
        f_d = np.where(keep, f_d, 0).astype(np.float32)
        f_n = np.where(keep[..., None], f_n.transpose(1, 2, 0), 0).astype(np.float32)
        maps = {
            "depth_raw": ex.resize_nearest(raw_d, (Ho, Wo)),
            "normal_raw": ex.resize_nearest(raw_n, (Ho, Wo)),
            "depth": ex.resize_nearest(f_d, (Ho, Wo)),
            "normal": ex.resize_nearest(f_n, (Ho, Wo)),
        }
        if conf is not None:
            maps["confidence"] = ex.resize_nearest(np.asarray(conf, dtype=np.float32), (Ho, Wo))
        for kind, arr in maps.items():
            if "npy" not in formats and "pfm" not in formats:
                break  # depth/, normal/... exist only for the array formats
            target = out / kind / stem
            target.parent.mkdir(parents=True, exist_ok=True)
            if "npy" in formats:
                np.save(target.with_name(target.name + ".npy"), np.ascontiguousarray(arr, dtype=np.float32))
                count["npy"] += 1
            if "pfm" in formats:
                ex.write_pfm(target.with_name(target.name + ".pfm"), arr)
                count["pfm"] += 1
        if "bin" in formats:
            for kind, suffix in (("raw", "photometric"), ("", "geometric")):
                sep = "_" if kind else ""
                ex.write_colmap_bin(colmap / "stereo" / "depth_maps" / f"{name}.{suffix}.bin", maps["depth" + sep + kind])
                ex.write_colmap_bin(colmap / "stereo" / "normal_maps" / f"{name}.{suffix}.bin", maps["normal" + sep + kind])
                count["bin"] += 2
            observations[v] = _observe(tie_points, K_orig[v], meta.cam_T_world[v], maps["depth_raw"])
            img = store.read_image(v)
            img = cv2.resize(img, (Wo, Ho), interpolation=cv2.INTER_LINEAR) if img.shape[:2] != (Ho, Wo) else img
            _write_image(colmap / "images" / name, img)
        if "png" in formats:
            rng = depth_range
            prev = out / "preview"
            ex.write_png(prev / f"{stem}_depth.png", ex.depth_preview(maps["depth"], rng))
            ex.write_png(prev / f"{stem}_depth_raw.png", ex.depth_preview(maps["depth_raw"], rng))
            ex.write_png(prev / f"{stem}_normal.png", ex.normal_preview(maps["normal"]))
            count["png"] += 3
    if "bin" in formats:
        ex.write_colmap_text_model(colmap / "sparse", meta.names, K_orig, meta.cam_T_world, sizes,
                                   points=tie_points, observations=observations)
        (colmap / "stereo").mkdir(parents=True, exist_ok=True)
        (colmap / "stereo" / "fusion.cfg").write_text("".join(f"{meta.names[v]}\n" for v in views))
    summary["views"] = len(views)
    # fraction of pixels with a depth, raw and filtered (mean over views): completeness given up
    # for accuracy (`patchflow eval --depth-dir OUT` scores both)
    summary["density"] = {k: float(np.mean(x)) for k, x in density.items()}
    return summary


def filtered_maps(store, meta, view: int, stage: int, num_stages: int, fusion_opts):
    """(depth (H, W), normal (3, H, W), keep (H, W) bool, confidence (H, W) or None) of one view
    at the fusion resolution. The final stage's keep mask and confidence are the ones the job's
    fusion stored; other stages (or a store fused by an older version) are checked against
    their pair sources' maps of that stage, as fusion would."""
    from pipeline.fusion import consistency_mask, fusion_input_maps
    from service.fusion_step import map_getter

    get_maps = map_getter(store, stage)
    if stage == num_stages - 1 and store.confidence_done(view):
        c = store.read_confidence(view)
        f_d, f_n = fusion_input_maps(view, meta, get_maps, fusion_opts)
        return f_d, f_n, c["keep"].astype(bool), c["confidence"]
    f_d, f_n, keep = consistency_mask(view, meta, get_maps, fusion_opts)
    return f_d, f_n, keep, None


def _tie_points(store, meta, max_points: int = 20000) -> np.ndarray:
    """World points (P, 3) for the COLMAP model's tracks: the scene's sparse points, else a
    regular subsample of the fused cloud (COLMAP's fusion chooses image pairs from them)."""
    if meta.points3d is not None and len(meta.points3d):
        pts = np.asarray(meta.points3d, dtype=np.float64)
        return pts[:: max(1, len(pts) // max_points)]
    total = store.fused_count() if store.fused_parts() else 0
    if total == 0:
        return np.zeros((0, 3))
    step = max(1, total // max_points)
    return np.concatenate([np.asarray(p[::step], dtype=np.float64) for p, _, _ in store.iter_fused()])


def _observe(points: np.ndarray, K: np.ndarray, cam_T_world: np.ndarray, depth: np.ndarray,
             max_relative_depth: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Ids (M,) and pixels (M, 2) of the points seen by a view: in front, inside, and within
    2% of its depth map (H, W) at the nearest pixel (pixel centres at integers)."""
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    x = points @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = x[:, 2]
    zs = np.where(z > 1e-12, z, 1.0)
    uv = (x @ K.T)[:, :2] / zs[:, None]
    H, W = depth.shape
    ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    ok = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    d = np.zeros(len(points))
    d[ok] = depth[vi[ok], ui[ok]]
    ok &= (d > 0) & (np.abs(d - z) < max_relative_depth * np.maximum(d, 1e-12))
    ids = np.flatnonzero(ok)
    return ids, uv[ids]


def _write_image(path: Path, rgb: np.ndarray) -> None:
    """Image for the COLMAP workspace under its own name (JPEG names get quality 100)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, 100] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise OSError(f"{path}: could not write image")


def main(args: argparse.Namespace) -> int:
    from storage.store import JobStore

    formats = parse_formats(args.formats)
    path = Path(args.store)
    if not path.is_dir():
        raise PatchflowInputError("no job store here", path=str(path))
    store = JobStore.open(path, read_only=True)
    views = None
    if args.views:
        try:
            views = [int(x) for x in args.views.split(",") if x.strip()]
        except ValueError:
            raise PatchflowInputError(f"expected comma-separated integers, got {args.views!r}", field="--views") from None
    depth_range = None
    if args.depth_range:
        try:
            lo, hi = (float(x) for x in args.depth_range.split(","))
        except ValueError:
            raise PatchflowInputError(f"expected LO,HI, got {args.depth_range!r}", field="--depth-range") from None
        if not (0 <= lo < hi and np.isfinite(hi)):
            raise PatchflowInputError(f"need 0 <= LO < HI, got {args.depth_range!r}", field="--depth-range")
        depth_range = (lo, hi)
    summary = export_store(store, args.out, formats, views=views, stage=args.stage, progress=not args.quiet,
                           depth_range=depth_range)
    files = ", ".join(f"{k}: {n}" for k, n in summary["files"].items())
    pts = f", {summary['points']} points" if "points" in summary else ""
    print(f"exported {summary.get('views', 0)} views (stage {summary['stage']}){pts} to {summary['out']} ({files})")
    if "points" in summary:
        from service.fusion_step import cloud_warnings

        for w in cloud_warnings(store):
            print(f"warning: {w}", file=sys.stderr)
    if "density" in summary:
        d = summary["density"]
        print(f"pixels with depth: raw {100 * d['raw']:.1f} %, filtered {100 * d['filtered']:.1f} % "
              "(depth_raw/ vs depth/)")
    return 0
