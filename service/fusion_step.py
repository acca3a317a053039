"""Fusion step: fuse a group of reference views from the job store into one fused part, and
stream all parts into one binary PLY.

Reads the final-stage maps through the store's zarr arrays (chunked reads; `pipeline.fusion`
only slices them), writes the part and its done-marker last; a complete part is skipped
unless `overwrite`. Memory per task is bounded by the part's own points plus a few images.
"""
from __future__ import annotations

import logging
import pprint
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.fusion import fuse_view
from pipeline.options import FusionOptions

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


def final_stage(spec) -> int:
    return len(spec.patchmatch.scales) - 1


def fusion_options(spec) -> FusionOptions:
    opts = getattr(spec, "fusion", None)
    return opts if isinstance(opts, FusionOptions) else FusionOptions()


def fusion_step(spec, store, views: Sequence[int] | int, part: int | Sequence[int], overwrite: bool = False,
                run_id: str | None = None) -> dict:
    """Fuse reference `views` (final-stage maps) into fused part `part` of `store`.

    Also accepts (spec, store, part, views). Returns {'part', 'views', 'computed', 'points',
    'seconds'}; computed is False when the part was already complete and not overwritten.
    """
    if isinstance(views, (int, np.integer)) and not isinstance(part, (int, np.integer)):
        views, part = part, views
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
    get_maps = map_getter(store, stage)
    max_src = max((len(meta.sources(v)) for v in views), default=0)
    get_image = _ImageCache(store, capacity=max_src + 2)
    pts, nrm, col = [], [], []
    for v in views:
        if not store.maps_done(stage, v):
            raise KeyError(f"{store.path}: fusion part {part} needs stage {stage} maps of view {v}, not written yet")
        p, n, c = fuse_view(v, meta, get_maps, get_image, opts)
        pts.append(p)
        nrm.append(n)
        col.append(c)
    if pts:
        points, normals, colors = np.concatenate(pts), np.concatenate(nrm), np.concatenate(col)
    else:
        points, normals, colors = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    seconds = time.perf_counter() - t0
    attrs = {"views": views, "stage": stage, "seconds": seconds, "run_id": run_id or ""}
    store.write_fused_part(part, points, normals, colors, attrs=attrs, overwrite=overwrite)
    out.update(computed=True, points=int(len(points)), seconds=seconds)
    return out


def default_ply_path(store) -> Path:
    """Where a job's PLY goes by default: next to the store, `<store name without .zarr>.ply`."""
    name = str(store.path).rstrip("/").rsplit("/", 1)[-1]
    ply = (name[:-5] if name.endswith(".zarr") else name) + ".ply"
    if getattr(store, "remote", False):
        return store.sibling(ply)  # an object-store URL beside the store
    return Path(store.path).with_name(ply)


def write_ply(*args, overwrite: bool = True, path: str | Path | None = None) -> dict:
    """Stream every complete fused part of a store into one binary little-endian PLY.

    Forms: write_ply(store, path=None) or write_ply(spec, store, overwrite=...) (the DAG's).
    Without a path the PLY goes to `default_ply_path(store)`. With overwrite=False an existing
    PLY with the store's point count is kept. Returns {'ply': path, 'points': n, 'computed'}.
    """
    from storage.export import PlyWriter, ply_vertex_count

    if len(args) == 2 and hasattr(args[1], "iter_fused"):
        store = args[1]
    elif len(args) == 2:
        store, path = args[0], args[1]
    elif len(args) == 1:
        store = args[0]
    else:
        raise TypeError("write_ply(store, path=None) or write_ply(spec, store)")
    path = path if path is not None else default_ply_path(store)
    from storage.store import is_url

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
    import tempfile

    from storage.export import PlyWriter, ply_vertex_count
    from storage.store import _fsspec_for

    fs = _fsspec_for(url)[0]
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
