"""`read_scene`: the spec's scene from its files to working-resolution cameras and a view graph.

Dispatches to the format readers (`colmap.py`, `mvsnet.py`), then resolves depth ranges
(spec, cam files or sparse points) and source views (`views.py`), reference views by name and
working sizes. It reads camera/model files and image headers, never pixels, and writes
nothing; the importer (`service/job/importer.py`) copies the result into the store.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from patchflow.pipeline.camera import scale_intrinsics
from patchflow.pipeline.types import SceneMeta
from patchflow.service.scenes.paths import resolve_dir, scene_error
from patchflow.service.scenes.colmap import read_colmap
from patchflow.service.scenes.images import working_size
from patchflow.service.scenes.mvsnet import read_mvsnet
from patchflow.service.scenes.remote import is_remote_scene, mirror_scene
from patchflow.service.scenes.types import LoadedScene, RawScene
from patchflow.service.scenes.views import (
    ViewSelectionOptions,
    capture_order,
    clamp_depth_ranges,
    select_source_views,
    sparse_depth_ranges,
)
from patchflow.service.job.spec import ColmapSource, JobSpec

log = logging.getLogger(__name__)

__all__ = ["read_scene"]


def read_scene(spec: JobSpec, options: ViewSelectionOptions | None = None) -> LoadedScene:
    """Read, validate and prepare the spec's scene at working resolution.

    Reads camera/model files and image headers (not the pixels). Raises PatchflowInputError
    naming the file and field for any bad input. `options`: view selection and depth-range
    rules (defaults when None).
    """
    options = options or ViewSelectionOptions()
    if is_remote_scene(spec):  # s3://bucket/prefix: read an up-to-date local mirror
        spec = mirror_scene(spec)
    src = spec.scene
    root = Path(src.path).expanduser()
    if not root.is_dir():
        raise scene_error("scene folder does not exist", root, "scene.path")
    if isinstance(src, ColmapSource):
        raw = read_colmap(src, root)
        where = root / src.sparse_dir
    else:
        raw = read_mvsnet(src, root, use_depth_lines=spec.depth_range is None)
        where = resolve_dir(root, src.cams_dir)
    given, origin = _depth_ranges(spec, raw, where, options)
    ranges = clamp_depth_ranges(given, options)
    origin += _raised_minima_note(given, ranges, raw.names, options)
    mode = src.view_selection if isinstance(src, ColmapSource) else "covisibility"
    order = capture_order(raw.names)
    if mode == "sequence" and order is None:
        raise scene_error("view_selection 'sequence' needs image names that end in distinct frame numbers "
                   f"(e.g. '00012.png'), got {raw.names[0]!r}, ...", root / src.images_dir,
                   "scene.view_selection")
    log.info("view selection: %s", mode if mode != "auto" else ("sequence" if order is not None else "covisibility"))
    pairs, pair_scores = select_source_views(
        raw.cam_T_world, ranges, spec.num_source_views, points3d=raw.points3d, obs_view=raw.obs_view,
        obs_point=raw.obs_point, listed_pairs=raw.pairs, order=order, mode=mode, K=raw.K,
        sizes=raw.original_sizes, options=options,
    )

    ref_views = _ref_views_by_name(spec, raw, root)
    K_work, sizes = _working_cameras(raw, spec.max_image_size_px)
    ref_views = _with_sources(ref_views, pairs, spec, raw, root, options)
    meta = SceneMeta(
        names=list(raw.names),
        K=K_work.astype(np.float64),
        cam_T_world=raw.cam_T_world.astype(np.float64),
        sizes=sizes.astype(np.int64),
        original_sizes=raw.original_sizes.astype(np.int64),
        depth_ranges=ranges.astype(np.float64),
        pairs=pairs,
        pair_scores=pair_scores,
        ref_views=ref_views,
        points3d=raw.points3d,
    )
    return LoadedScene(meta=meta, image_paths=list(raw.image_paths), source=src, distortion=list(raw.distortion),
                       depth_origin=origin)


def _raised_minima_note(given: np.ndarray, clamped: np.ndarray, names: list[str],
                        options: ViewSelectionOptions) -> str:
    """'' or a note (also logged as a warning) on the views whose depth min the degenerate-range
    guard raised; given, clamped: (N, 2) scene units."""
    raised = np.flatnonzero(clamped[:, 0] > given[:, 0])
    if raised.size == 0:
        return ""
    v = int(raised[0])
    note = (
        f"depth min of {raised.size} view(s) raised to max x {options.min_depth_fraction:g} "
        f"(max/min at most {1 / options.min_depth_fraction:g}), e.g. '{names[v]}' "
        f"{given[v, 0]:.4g} -> {clamped[v, 0]:.4g}"
    )
    log.warning("%s", note)
    return "; " + note


def _depth_ranges(spec: JobSpec, raw: RawScene, where: Path,
                  options: ViewSelectionOptions) -> tuple[np.ndarray, str]:
    """((N, 2) unclamped depth ranges, scene units; where they came from): the spec's, else
    the cam files', else from sparse points."""
    N = len(raw.names)
    if spec.depth_range is not None:
        ranges = np.tile(np.asarray(spec.depth_range, dtype=np.float64), (N, 1))
        origin = "the job spec's depth_range"
    elif raw.depth_ranges is not None:
        ranges = raw.depth_ranges
        origin = raw.depth_origin or "the scene files"
    elif raw.points3d is not None:
        ranges = sparse_depth_ranges(raw.cam_T_world, raw.K, raw.original_sizes, raw.points3d,
                                     raw.obs_view, raw.obs_point, options)
        origin = "the sparse points each view sees"
        missing = np.flatnonzero(np.isnan(ranges[:, 0]))
        if missing.size:
            raise scene_error(
                f"no depth range for view '{raw.names[missing[0]]}': it sees no sparse points; set "
                "depth_range in the job spec",
                where,
                "depth_range",
            )
    else:
        raise scene_error(
            "the scene gives no depth range (no sparse points, no depth line): set depth_range "
            "in the job spec",
            where,
            "depth_range",
        )
    return ranges, origin


def _ref_views_by_name(spec: JobSpec, raw: RawScene, root: Path) -> list[int]:
    """View indices of spec.ref_views (every view when unset); an unknown name is an error
    that suggests the closest image name."""
    if spec.ref_views is None:
        return list(range(len(raw.names)))
    index = {n: i for i, n in enumerate(raw.names)}
    ref_views = []
    for k, name in enumerate(spec.ref_views):
        if name not in index:
            stem = Path(name).stem
            close = [n for n in raw.names if Path(n).stem == stem]
            if not close and stem.isdigit():  # '12' for '00000012.jpg'
                close = [n for n in raw.names if Path(n).stem.isdigit() and int(Path(n).stem) == int(stem)]
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise scene_error(f"image '{name}' is not in the scene{hint}", root, f"ref_views[{k}]")
        ref_views.append(index[name])
    return ref_views


def _working_cameras(raw: RawScene, max_image_size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(K (N,3,3), sizes (N,2) (H,W)) at working resolution."""
    N = len(raw.names)
    K_work = np.zeros_like(raw.K)
    sizes = np.zeros_like(raw.original_sizes)
    for v in range(N):
        h0, w0 = (int(x) for x in raw.original_sizes[v])
        h, w = working_size(h0, w0, max_image_size_px)
        sizes[v] = (h, w)
        K_work[v] = scale_intrinsics(raw.K[v], w / w0, h / h0)
    return K_work, sizes


def _with_sources(ref_views: list[int], pairs: np.ndarray, spec: JobSpec, raw: RawScene, root: Path,
                  options: ViewSelectionOptions) -> list[int]:
    """ref_views without the views that have no source view: an error naming the view when
    the spec asked for it, else a warning (an error when none is left)."""
    no_src = [v for v in ref_views if pairs[v, 0] < 0]
    if no_src and spec.ref_views is not None:
        v = no_src[0]
        k = ref_views.index(v)
        if raw.pair_file is not None:
            line = raw.pair_lines.get(v)
            why = (f"its row in {raw.pair_file.name} (line {line}) lists no source views" if line is not None
                   else f"{raw.pair_file.name} does not list it")
            raise scene_error(
                f"reference view '{raw.names[v]}' has no usable source view: {why}; add sources "
                "to its row in the pair file or remove it from ref_views (it can still serve as "
                "a source of other views)",
                raw.pair_file,
                f"ref_views[{k}]",
            )
        raise scene_error(
            f"reference view '{raw.names[v]}' has no usable source view (no other view shares "
            "enough sparse points with a triangulation angle of at least "
            f"{options.min_triangulation_angle_deg:g} degree); remove it from ref_views",
            root,
            f"ref_views[{k}]",
        )
    if no_src:
        log.warning(
            "%d view(s) without a usable source view are not reconstructed: %s",
            len(no_src),
            [raw.names[v] for v in no_src[:5]],
        )
        ref_views = [v for v in ref_views if v not in set(no_src)]
        if not ref_views:
            raise scene_error("no view has a usable source view: nothing to reconstruct", root, "ref_views")
    return ref_views
