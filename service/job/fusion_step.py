"""Fusion step: fuse a group of reference views from the job store into one fused part, and
stream all parts into one binary PLY.

Each reference is fused against the views the job plan (`plan.py`) picks among every view that
has maps (see `pipeline.fusion.fusion_views`), each at its finest computed stage. Maps are read
through the store's zarr arrays (chunked reads; `pipeline.fusion` only slices them). Per
reference view the step writes its confidence and masks (store `confidence/`), then the part and
its done-marker last; a complete part is skipped unless `overwrite`. Memory per task is bounded
by the part's own points plus a few images.
"""
from __future__ import annotations

import json
import logging
import pprint
import tempfile
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from patchflow.pipeline.fusion import fuse_view_full
from patchflow.pipeline.options import FusionOptions
from patchflow.service.job.masks import filter_fused, roi_of_store
from patchflow.service.job.plan import final_stage, fusion_options, job_plan
from patchflow.storage.export import PlyWriter, ply_vertex_count
from patchflow.storage.store import fsspec_for, is_url

log = logging.getLogger(__name__)


class _ImageCache:
    """Working images by view, least recently used dropped beyond `capacity` (bounded memory)."""

    def __init__(self, store, capacity: int):
        self.store = store
        self.capacity = max(1, int(capacity))
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def __call__(self, view: int) -> np.ndarray:
        img = self._cache.get(view)
        if img is None:
            img = self.store.read_image(view)
            self._cache[view] = img
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(view)
        return img


def map_getter(store, stage: int):
    """get_maps(view) for fusion: the zarr depth/normal arrays of `stage`, None when missing."""

    def get_maps(view: int) -> dict[str, Any] | None:
        if not store.maps_done(stage, view):
            return None
        return {"depth": store.map_array(stage, view, "depth"), "normal": store.map_array(stage, view, "normal")}

    return get_maps


def finest_map_getter(store, finest: dict[int, int]):
    """get_maps(view) for fusion: depth/normal/score zarr arrays of the view's finest planned
    stage (`finest[view]`), None when the view has none or they are not written."""

    def get_maps(view: int) -> dict[str, Any] | None:
        k = finest.get(int(view))
        if k is None or not store.maps_done(k, view):
            return None
        return {n: store.map_array(k, view, n) for n in ("depth", "normal", "score")}

    return get_maps


def fusion_step(spec, store, views: Sequence[int], part: int, overwrite: bool = False,
                run_id: str | None = None) -> dict:
    """Fuse reference `views` (finest-stage maps, against the views of the job plan) into fused
    part `part` of `store`, writing each view's confidence first.

    Returns {'part', 'views', 'computed', 'points', 'pixels', 'seconds'}: pixels = reconstructed
    (valid-depth) reference pixels at the fusion resolution; computed is False when the part was
    already complete and not overwritten.
    """
    views = [int(v) for v in views]
    part = int(part)
    out: dict = {"part": part, "views": views, "computed": False}
    if not overwrite and store.marker("fused", part) is not None:
        return out
    t0 = time.perf_counter()
    opts = fusion_options(spec)
    stage = final_stage(spec)
    log.info("fusion part %d, views %s, stage %d, options:\n%s", part, views, stage, pprint.pformat(opts.model_dump()))
    meta = store.read_scene()
    plan = job_plan(spec, meta, fusion_refs=views)  # its own references only
    finest, plan_sources = plan.finest_stage, plan.fusion_sources
    get_maps = finest_map_getter(store, finest)
    score_max = float(spec.patchmatch.score_max)
    max_src = max((len(plan_sources.get(v, [])) for v in views), default=0)
    get_image = _ImageCache(store, capacity=max_src + 2)
    box = roi_of_store(store)  # region of interest resolved at import (None without one)
    pts, nrm, col = [], [], []
    pixels = 0
    used: dict[str, list[int]] = {}
    for v in views:
        k = finest.get(v, stage)
        if not store.maps_done(k, v):
            raise KeyError(f"{store.path}: fusion part {part} needs stage {k} maps of view {v}, not written yet")
        srcs = [j for j in plan_sources.get(v, meta.sources(v)) if get_maps(j) is not None]
        fv = fuse_view_full(v, meta, get_maps, get_image, opts, sources=srcs, score_max=score_max)
        n_pix = fv.pixels
        pixels += n_pix
        used[str(v)] = srcs
        store.write_confidence(
            v,
            {"confidence": fv.confidence, "keep": fv.keep, "consistent_views": fv.consistent,
             "cost_confidence": fv.cost_confidence if fv.cost_confidence is not None
             else np.zeros_like(fv.confidence)},
            attrs={"stage": k, "sources": srcs, "stages": {str(j): finest[j] for j in srcs},
                   "reconstructed_pixels": n_pix, "fused_points": int(len(fv.points)),
                   "min_consistent_views": opts.min_consistent_views,
                   "min_cost_confidence": opts.min_cost_confidence, "run_id": run_id or ""},
            overwrite=True,
        )
        # masks / ROI (service/job/masks.py): no point from a masked pixel or outside the box
        p, n, c = filter_fused(fv.points, fv.normals, fv.colors, meta, v, store.read_mask(v), box)
        pts.append(p)
        nrm.append(n)
        col.append(c)
    if pts:
        points, normals, colors = np.concatenate(pts), np.concatenate(nrm), np.concatenate(col)
    else:
        points, normals, colors = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    seconds = time.perf_counter() - t0
    attrs = {"views": views, "stage": stage, "seconds": seconds, "run_id": run_id or "",
             "reconstructed_pixels": pixels, "sources": used}
    store.write_fused_part(part, points, normals, colors, attrs=attrs, overwrite=overwrite)
    out.update(computed=True, points=int(len(points)), pixels=pixels, seconds=seconds)
    return out


def default_ply_path(store) -> Path:
    """Where a job's PLY goes by default: next to the store, `<store name without .zarr>.ply`."""
    name = str(store.path).rstrip("/").rsplit("/", 1)[-1]
    ply = (name[:-5] if name.endswith(".zarr") else name) + ".ply"
    if store.remote:
        return store.sibling(ply)  # an object-store URL beside the store
    return Path(store.path).with_name(ply)


def write_ply(store, path: str | Path | None = None, *, overwrite: bool = True) -> dict:
    """Stream every complete fused part of `store` into one binary little-endian PLY.

    Without a path the PLY goes to `default_ply_path(store)`. With overwrite=False an existing
    PLY with the store's point count is kept. Returns {'ply': path, 'points': n, 'computed'}.
    """
    path = path if path is not None else default_ply_path(store)
    if is_url(path):
        return _write_remote_ply(store, str(path), overwrite)
    path = Path(path)
    count = int(store.fused_count())
    if not overwrite and path.exists():
        try:
            if ply_vertex_count(path) == count:
                return {"ply": str(path), "points": count, "computed": False}
        except (ValueError, OSError):
            pass
    with PlyWriter(path, count=count) as w:
        for points, normals, colors in store.iter_fused():
            w.write(points, normals, colors)
    return {"ply": str(path), "points": count, "computed": True}


def _write_remote_ply(store, url: str, overwrite: bool) -> dict:
    """The PLY of an object-store job: streamed to a local temporary file, then uploaded in
    one put (S3 objects appear whole), kept when it already holds the store's point count."""
    fs = fsspec_for(url)[0]
    count = int(store.fused_count())
    with tempfile.TemporaryDirectory(prefix="patchflow-ply-") as tmp:
        local = Path(tmp) / "job.ply"
        if not overwrite:
            try:
                fs.invalidate_cache(url)
                if fs.exists(url):
                    with fs.open(url, "rb") as fh:
                        local.write_bytes(fh.read(4096))
                    if ply_vertex_count(local) == count:
                        return {"ply": url, "points": count, "computed": False}
            except (ValueError, OSError):
                pass
        with PlyWriter(local, count=count) as w:
            for points, normals, colors in store.iter_fused():
                w.write(points, normals, colors)
        fs.put_file(str(local), url)
    return {"ply": url, "points": count, "computed": True}


#: A cloud with fewer points than this fraction of the reconstructed reference pixels gets a
#: warning (issue: scattered reference views fuse to an almost empty PLY without one).
MIN_POINT_FRACTION = 0.01


def cloud_warnings(store) -> list[str]:
    """Warnings about a job's fused cloud: none while no part is complete; one when it has no
    points or fewer than MIN_POINT_FRACTION of the reconstructed reference pixels, with the
    likely reason (reference views without enough overlapping views with maps, or fusion
    thresholds too strict for these maps). Reads only the parts' markers and the job JSON."""
    parts = store.fused_parts()
    if not parts:
        return []
    points = int(store.fused_count())
    pixels = 0
    known = True
    sources: dict[int, list[int]] = {}
    for p in parts:
        m = store.marker("fused", p) or {}
        if "reconstructed_pixels" not in m:
            known = False
        pixels += int(m.get("reconstructed_pixels") or 0)
        for v, srcs in (m.get("sources") or {}).items():
            sources[int(v)] = list(srcs)
    if points > 0 and (not known or points >= MIN_POINT_FRACTION * pixels):
        return []
    try:
        d = json.loads(store.job_json or "{}").get("fusion") or {}
        opts = FusionOptions(**d)
    except Exception:  # noqa: BLE001 - another version's fields: report with the defaults
        opts = FusionOptions()
    share = f"{100.0 * points / pixels:.2f} % of the {pixels} reconstructed reference pixels" if pixels else \
        "no reference pixel has a depth"
    head = f"the fused point cloud has {points} points ({share}, under {100 * MIN_POINT_FRACTION:g} %)"
    if known and pixels == 0:
        return [head + "; likely reason: the depth maps are empty (check the scene's depth range "
                "and calibration)"]
    few = sorted(v for v, s in sources.items() if len(s) < opts.min_consistent_views)
    if opts.min_consistent_views <= opts.max_fusion_views and sources and len(few) * 2 >= len(sources):
        return [head + f"; likely reason: scattered reference views: {len(few)} of {len(sources)} "
                f"reference views have fewer than fusion.min_consistent_views="
                f"{opts.min_consistent_views} overlapping views with depth maps; reconstruct more "
                "neighbouring views (ref_views), or lower fusion.min_consistent_views"]
    return [head + "; likely reason: fusion thresholds too strict for these maps (fusion."
            f"max_reprojection_px={opts.max_reprojection_px:g}, max_relative_depth="
            f"{opts.max_relative_depth:g}, max_normal_deg={opts.max_normal_deg:g}, "
            f"min_consistent_views={opts.min_consistent_views}, min_cost_confidence="
            f"{opts.min_cost_confidence:g}); relax them, or check the calibration"]
