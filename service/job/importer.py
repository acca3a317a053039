"""Scene import step: read and validate a scene, then copy cameras and working images to the store.

Owns the first step of a job. Every check (spec, model files, image headers, image decoding)
runs before the first byte is written, so bad input never leaves a partial array marked
complete. Resumable: cameras and each image carry their own done-marker and complete ones are
skipped unless `overwrite`. It never computes features or maps.
"""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from tqdm import tqdm

from patchflow.pipeline.types import SceneMeta
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.masks import apply_roi_to_meta, prepare_view_masks, resolve_scene_roi, scene_extent_attrs
from patchflow.service.scenes import LoadedScene, load_working_image, read_scene, verify_image_decodes
from patchflow.service.job.spec import JobSpec

log = logging.getLogger(__name__)

__all__ = ["import_scene"]

# Working images kept in memory between the validation pass and the write pass (else decoded twice).
CACHE_BUDGET_BYTES = 512 * 2**20


def _threads() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def _same_cameras(a: SceneMeta, b: SceneMeta) -> bool:
    return (
        list(a.names) == list(b.names)
        and np.array_equal(np.asarray(a.sizes), np.asarray(b.sizes))
        and np.allclose(np.asarray(a.K), np.asarray(b.K), rtol=0, atol=1e-9)
        and np.allclose(np.asarray(a.cam_T_world), np.asarray(b.cam_T_world), rtol=0, atol=1e-9)
    )


def import_scene(spec: JobSpec, store, overwrite: bool = False, progress: bool = False) -> SceneMeta:
    """Import `spec.scene` into `store` (a storage.store.JobStore); returns the stored SceneMeta.

    Validates everything first (raises PatchflowInputError naming file and field), then writes
    the cameras (`store.write_scene`) and each working image (`store.write_image`, (H, W, 3)
    uint8 RGB at `meta.sizes[v]`), each with its done-marker. Complete parts are kept unless
    `overwrite`; a store whose cameras differ from the scene on disk is refused.
    """
    t0 = time.perf_counter()
    scene: LoadedScene = read_scene(spec)
    # Region of interest and masks (service/job/masks.py): the box is resolved and the depth
    # ranges clipped before anything is written; every mask file is read and checked here too.
    box = resolve_scene_roi(spec, scene.meta)
    meta = apply_roi_to_meta(scene.meta, box)
    scene.meta = meta
    view_masks = prepare_view_masks(spec, scene, meta, box)
    scene_attrs = {"step": "import", **scene_extent_attrs(spec, box, view_masks)}
    N = meta.num_views

    rewrite_all = overwrite
    if store.scene_done() and not overwrite:
        stored = store.read_scene()
        if not _same_cameras(stored, meta):
            raise PatchflowInputError(
                "the store holds cameras that differ from the scene files on disk (the scene "
                "changed since the import); rerun with overwrite or use a new store",
                path=str(store.path),
                field="scene/cameras",
            )
    todo = [v for v in range(N) if rewrite_all or not store.image_done(v)]

    # Validation pass: decode every image that will be written (kept when memory allows).
    per_image = [int(np.prod(meta.sizes[v])) * 3 for v in todo]
    keep = sum(per_image) <= CACHE_BUDGET_BYTES
    cache: dict[int, np.ndarray] = {}

    def check(v: int):
        if keep:
            return v, load_working_image(scene, v)
        verify_image_decodes(scene, v)
        return v, None

    if todo:
        with ThreadPoolExecutor(_threads()) as pool:
            for v, img in pool.map(check, todo):
                if img is not None:
                    cache[v] = img
    t_check = time.perf_counter() - t0

    # Write pass.
    store.write_scene(meta, attrs=scene_attrs, overwrite=overwrite)
    for v, m in (view_masks or {}).items():
        store.write_mask(v, m, attrs={"step": "import"}, overwrite=overwrite)
    bar = None
    if progress:
        bar = tqdm(total=len(todo), desc="import images", unit="img")

    def load(v: int) -> tuple[int, np.ndarray]:
        return v, cache.pop(v) if v in cache else load_working_image(scene, v)

    batch = 2 * _threads()  # bounded: at most this many decoded images wait for their write
    with ThreadPoolExecutor(_threads()) as pool:
        for start in range(0, len(todo), batch):
            for v, img in pool.map(load, todo[start : start + batch]):
                store.write_image(v, img, attrs={"step": "import"}, overwrite=rewrite_all)
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    log.info(
        "imported %d views (%d images written) in %.2f s (validation %.2f s)",
        N,
        len(todo),
        time.perf_counter() - t0,
        t_check,
    )
    return store.read_scene()
