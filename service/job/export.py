"""Export of a job store: fused PLY, per-view depth/normal maps (.npy, .pfm, COLMAP .bin)
before and after fusion filtering, a COLMAP dense workspace and PNG previews.

Owns what is exported and how it is filtered (the fusion masks, the COLMAP tie points); the
byte layouts are `storage/export.py`'s, the command line is `service/commands/export.py`'s.
Callable without argparse: `export_store(store, out, formats)`.

Layout of OUT (stem = image file name without extension; maps at the ORIGINAL image
resolution, float32, scene units, 0 where no depth; normals (H, W, 3), camera frame):
  fused.ply                                   binary PLY: x y z nx ny nz red green blue
  depth/<stem>.npy|.pfm, normal/<stem>.npy|.pfm          filtered: the pixels fusion kept
  depth_raw/<stem>.npy|.pfm, normal_raw/<stem>.npy|.pfm  final PatchMatch stage, unfiltered
  confidence/<stem>.npy|.pfm    per-pixel confidence in [0, 1] (only for views fused by the job)
  colmap/  COLMAP dense workspace: images/, sparse/ (text, PINHOLE), stereo/fusion.cfg,
           stereo/{depth,normal}_maps/<name>.{photometric,geometric}.bin (raw, filtered)
  preview/<stem>_depth.png, <stem>_depth_raw.png, <stem>_normal.png
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from patchflow.service.errors import PatchflowInputError
from patchflow.storage import export as ex

FORMATS = ("ply", "npy", "pfm", "bin", "png")

__all__ = ["FORMATS", "export_store", "filtered_maps", "parse_formats"]


def parse_formats(text: str) -> list[str]:
    """'ply,npy' -> ['ply', 'npy']; PatchflowInputError (field --formats) for unknown ones."""
    fmts = [f.strip().lower().lstrip(".") for f in text.split(",") if f.strip()]
    bad = [f for f in fmts if f not in FORMATS]
    if bad or not fmts:
        raise PatchflowInputError(f"unknown format(s) {bad or text!r}; choose from {','.join(FORMATS)}",
                                  field="--formats")
    return fmts


def job_settings(store):
    """(number of stages, FusionOptions) from the store's job JSON."""
    from patchflow.pipeline.options import FusionOptions, PatchMatchOptions

    try:
        d = json.loads(store.job_json or "{}")
    except ValueError:
        d = {}
    try:
        from patchflow.service.job.spec import spec_from_dict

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


@dataclass
class _Colmap:
    """What the COLMAP workspace collects over the views: original-resolution intrinsics
    (V, 3, 3), image sizes (V, 2), tie points (P, 3) and each view's observations of them."""

    root: Path
    K: np.ndarray
    sizes: np.ndarray
    tie_points: np.ndarray
    observations: list = field(default_factory=list)


def export_store(store, out: str | Path, formats: list[str], views: list[int] | None = None,
                 stage: int | None = None, progress: bool = True,
                 depth_range: tuple[float, float] | None = None) -> dict:
    """Write the exports of `store` (an open JobStore) into `out`; returns a summary: out,
    stage, files (count per format), points (when a PLY was written), views, density (mean
    fraction of pixels with a depth, raw and filtered) and warnings (list of str).

    depth_range: (lo, hi) the depth previews colour over; None uses each map's 2nd-98th
    percentile of valid depths (the view's search range is wider than the object).
    Raises PatchflowInputError for a store without a scene or views without maps.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    num_stages, fusion_opts = job_settings(store)
    stage = num_stages - 1 if stage is None else int(stage)
    summary: dict = {"out": str(out), "stage": stage, "files": {f: 0 for f in formats}, "warnings": []}
    if "ply" in formats:
        _export_ply(store, out, summary)
    if not [f for f in formats if f != "ply"]:
        return summary
    if not store.scene_done():
        raise PatchflowInputError("the store has no scene yet (cameras not imported)", path=str(store.path))
    meta = store.read_scene()
    views = _export_views(store, meta, stage, views)
    if not views:
        summary["warnings"].append(f"no view has stage {stage} maps; no maps exported")
        return summary
    colmap = _colmap_setup(store, meta, out / "colmap") if "bin" in formats else None
    iterator = views
    if progress:
        from tqdm import tqdm

        iterator = tqdm(views, desc="export", unit="view", file=sys.stderr)
    density: dict[str, list[float]] = {"raw": [], "filtered": []}
    for v in iterator:
        maps = _view_maps(store, meta, v, stage, num_stages, fusion_opts, density)
        stem = _stem(meta.names[v])
        if "npy" in formats or "pfm" in formats:  # depth/, normal/... exist only for the array formats
            _write_arrays(out, stem, maps, formats, summary["files"])
        if colmap is not None:
            _write_colmap_view(store, meta, v, maps, colmap, summary["files"])
        if "png" in formats:
            _write_previews(out / "preview", stem, maps, depth_range, summary["files"])
    if colmap is not None:
        _finish_colmap(meta, views, colmap)
    summary["views"] = len(views)
    # fraction of pixels with a depth, raw and filtered (mean over views): completeness given up
    # for accuracy (`patchflow eval --depth-dir OUT` scores both)
    summary["density"] = {k: float(np.mean(x)) for k, x in density.items()}
    return summary


def _export_ply(store, out: Path, summary: dict) -> None:
    from patchflow.service.job.fusion_step import write_ply

    if store.fused_parts():
        res = write_ply(store, out / "fused.ply")
        summary["points"] = res["points"]
        summary["files"]["ply"] = 1
    else:
        summary["warnings"].append(f"{store.path} has no fused parts yet; no fused.ply written")


def _export_views(store, meta, stage: int, views: list[int] | None) -> list[int]:
    """The views to export: those asked for (each must have maps of `stage`), or all with maps."""
    if views is None:
        return [v for v in range(meta.num_views) if store.maps_done(stage, v)]
    missing = [v for v in views if not (0 <= v < meta.num_views and store.maps_done(stage, v))]
    if missing:
        raise PatchflowInputError(f"views {missing} have no stage {stage} maps", field="--views")
    return list(views)


def _view_maps(store, meta, v: int, stage: int, num_stages: int, fusion_opts, density: dict) -> dict:
    """One view's maps at the original resolution: depth_raw, normal_raw, depth, normal
    (filtered) and confidence (when fusion stored it); appends the view's densities."""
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
    return maps


def _write_arrays(out: Path, stem: Path, maps: dict, formats: list[str], count: dict) -> None:
    for kind, arr in maps.items():
        target = out / kind / stem
        target.parent.mkdir(parents=True, exist_ok=True)
        if "npy" in formats:
            np.save(target.with_name(target.name + ".npy"), np.ascontiguousarray(arr, dtype=np.float32))
            count["npy"] += 1
        if "pfm" in formats:
            ex.write_pfm(target.with_name(target.name + ".pfm"), arr)
            count["pfm"] += 1


def _write_previews(prev: Path, stem: Path, maps: dict, depth_range, count: dict) -> None:
    prev.mkdir(parents=True, exist_ok=True)
    (prev / f"{stem}_depth.png").write_bytes(ex.depth_preview_png(maps["depth"], depth_range))
    (prev / f"{stem}_depth_raw.png").write_bytes(ex.depth_preview_png(maps["depth_raw"], depth_range))
    ex.write_png(prev / f"{stem}_normal.png", ex.normal_preview(maps["normal"]))
    count["png"] += 3


def _colmap_setup(store, meta, root: Path) -> _Colmap:
    from patchflow.pipeline.camera import scale_intrinsics

    sizes = np.asarray(meta.original_sizes)
    K_orig = np.stack([scale_intrinsics(meta.K[i], sizes[i][1] / meta.sizes[i][1], sizes[i][0] / meta.sizes[i][0])
                       for i in range(meta.num_views)])
    observations = [(np.zeros(0, np.int64), np.zeros((0, 2)))] * meta.num_views
    return _Colmap(root, K_orig, sizes, _tie_points(store, meta), observations)


def _write_colmap_view(store, meta, v: int, maps: dict, colmap: _Colmap, count: dict) -> None:
    """A view's photometric (raw) and geometric (filtered) .bin maps, its image and the tie
    points it sees."""
    name = meta.names[v]
    stereo = colmap.root / "stereo"
    for kind, suffix in (("raw", "photometric"), ("", "geometric")):
        sep = "_" if kind else ""
        ex.write_colmap_bin(stereo / "depth_maps" / f"{name}.{suffix}.bin", maps["depth" + sep + kind])
        ex.write_colmap_bin(stereo / "normal_maps" / f"{name}.{suffix}.bin", maps["normal" + sep + kind])
        count["bin"] += 2
    colmap.observations[v] = _observe(colmap.tie_points, colmap.K[v], meta.cam_T_world[v], maps["depth_raw"])
    Ho, Wo = (int(x) for x in meta.original_sizes[v])
    img = store.read_image(v)
    img = cv2.resize(img, (Wo, Ho), interpolation=cv2.INTER_LINEAR) if img.shape[:2] != (Ho, Wo) else img
    _write_image(colmap.root / "images" / name, img)


def _finish_colmap(meta, views: list[int], colmap: _Colmap) -> None:
    ex.write_colmap_text_model(colmap.root / "sparse", meta.names, colmap.K, meta.cam_T_world, colmap.sizes,
                               points=colmap.tie_points, observations=colmap.observations)
    (colmap.root / "stereo").mkdir(parents=True, exist_ok=True)
    (colmap.root / "stereo" / "fusion.cfg").write_text("".join(f"{meta.names[v]}\n" for v in views))


def filtered_maps(store, meta, view: int, stage: int, num_stages: int, fusion_opts):
    """(depth (H, W), normal (3, H, W), keep (H, W) bool, confidence (H, W) or None) of one view
    at the fusion resolution. The final stage's keep mask and confidence are the ones the job's
    fusion stored; other stages (or a store fused by an older version) are checked against
    their pair sources' maps of that stage, as fusion would."""
    from patchflow.pipeline.fusion import consistency_mask, fusion_input_maps
    from patchflow.service.job.fusion_step import map_getter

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
    """Ids (M,) and pixels (M, 2) of the world points (P, 3) a view sees: in front, inside,
    and within 2% of its depth map (H, W) at the nearest pixel (pixel centres at integers).
    K: (3, 3) original-resolution intrinsics; cam_T_world: (4, 4) world -> camera."""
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
