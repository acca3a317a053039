"""Per-image masks and the region of interest at import: what each view may reconstruct.

Owns finding and reading mask files for the job spec's `masks` section (`MaskOptions` in
pipeline/options.py; COLMAP's
convention: `<mask folder>/<image name>.png`, e.g. `masks/a/img1.jpg.png`; `<image stem>.png`
is accepted too, as DTU ships them; pixel value <= threshold = ignore, 0 by default), and
`prepare_view_masks`: the working-size pixel mask of every view, the user's mask AND (with a
region of interest that skips outside pixels) the pixels whose ray meets the box. It also
resolves the ROI (`resolve_scene_roi`) and clips the depth ranges. Masks are written to the
store by `service/job/importer.py`; stage steps and fusion read them from there.
"""
from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from patchflow.pipeline.options import MaskOptions
from patchflow.pipeline.roi import RoiBox, clip_depth_ranges, ray_box_mask, resolve_roi
from patchflow.service.errors import PatchflowInputError

log = logging.getLogger(__name__)

__all__ = ["mask_file", "read_working_mask", "prepare_view_masks", "resolve_scene_roi",
           "apply_roi_to_meta"]


def mask_file(folder: Path, image_name: str) -> Path | None:
    """The mask file of `image_name` in `folder`: `<name>.png`, else `<name without ext>.png`."""
    for cand in (folder / f"{image_name}.png", folder / Path(image_name).with_suffix(".png")):
        if cand.is_file():
            return cand
    return None


def read_working_mask(path: Path, original_hw: tuple[int, int], working_hw: tuple[int, int],
                      threshold: int, distortion=None) -> np.ndarray:
    """(H, W) bool mask at working size (True = reconstruct) of one mask file.

    Raises PatchflowInputError naming the file when it cannot be read or its size differs
    from the image's. Undistorted like the image when the camera has distortion; downsized
    with INTER_AREA then thresholded at `threshold`.
    """
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise PatchflowInputError("not a readable mask image (OpenCV cannot decode it)", path=str(path),
                                  field="masks.path")
    if m.ndim == 3:
        m = m[:, :, :3].max(axis=2)
    if m.dtype == np.uint16:
        m = (m >> 8).astype(np.uint8)
    m = np.asarray(m, np.uint8)
    oh, ow = original_hw
    if m.shape != (oh, ow):
        raise PatchflowInputError(f"mask is {m.shape[1]}x{m.shape[0]} but its image is {ow}x{oh}",
                                  path=str(path), field="masks.path")
    if distortion is not None:
        K_orig, coeffs = distortion
        m = cv2.undistort(m, K_orig, coeffs, None, K_orig)
    h, w = working_hw
    if (h, w) != (oh, ow):
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
    return m > threshold


def resolve_scene_roi(spec, meta) -> RoiBox | None:
    """The spec's region of interest as a box (None without one); PatchflowInputError when
    `roi: auto` meets a scene without sparse points."""
    roi = spec.roi
    if roi is None:
        return None
    try:
        return resolve_roi(roi, meta.points3d)
    except ValueError as err:
        raise PatchflowInputError(f"{err}; give the box explicitly (roi: {{min_xyz, max_xyz}})",
                                  field="roi") from None


def apply_roi_to_meta(meta, box: RoiBox | None):
    """meta with depth ranges clipped to the box (the same object when box is None)."""
    if box is None:
        return meta
    return replace(meta, depth_ranges=clip_depth_ranges(box, meta.cam_T_world, meta.depth_ranges))


def prepare_view_masks(spec, scene, meta, box: RoiBox | None, views: list[int] | None = None
                       ) -> dict[int, np.ndarray] | None:
    """Working-size bool masks (True = reconstruct) of `views` (default all), or None when the
    job has neither masks nor a pixel-skipping ROI.

    Every mask file is found and checked before anything is returned, so a missing or broken
    mask refuses the job before the store is touched (missing_masks: error names the image).
    """
    mopts: MaskOptions | None = spec.masks
    roi = spec.roi
    use_roi = box is not None and roi is not None and roi.skip_outside_pixels
    if mopts is None and not use_roi:
        return None
    views = list(range(meta.num_views)) if views is None else list(views)
    files: dict[int, Path | None] = {}
    if mopts is not None:
        folder = Path(mopts.path).expanduser()
        if not folder.is_dir():
            raise PatchflowInputError("mask folder does not exist", path=str(folder), field="masks.path")
        missing = []
        for v in views:
            files[v] = mask_file(folder, meta.names[v])
            if files[v] is None:
                missing.append(meta.names[v])
        if missing and mopts.missing_masks == "error":
            more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
            raise PatchflowInputError(
                f"no mask for image '{missing[0]}'{more} (looked for '{missing[0]}.png' and "
                f"'{Path(missing[0]).with_suffix('.png')}'); add the masks or set "
                "masks.missing_masks: unmasked", path=str(folder), field="masks.path")
        if missing:
            log.warning("%d image(s) without a mask are reconstructed everywhere: %s", len(missing), missing[:5])
    out: dict[int, np.ndarray] = {}
    for v in views:
        hw = (int(meta.sizes[v][0]), int(meta.sizes[v][1]))
        m = np.ones(hw, bool)
        f = files.get(v)
        if f is not None:
            ohw = (int(meta.original_sizes[v][0]), int(meta.original_sizes[v][1]))
            dist = scene.distortion[v] if scene.distortion else None
            m &= read_working_mask(f, ohw, hw, mopts.threshold, dist)
        if use_roi:
            m &= ray_box_mask(box, meta.K[v], meta.cam_T_world[v], hw)
        out[v] = m
    return out


def scene_extent_attrs(spec, box: RoiBox | None, view_masks: dict[int, np.ndarray] | None) -> dict:
    """What the import records with the cameras' done-marker about the ROI and the masks
    (shown by `patchflow inspect`, read back by fusion through `roi_of_store`)."""
    out: dict = {}
    if box is not None:
        c = box.corners()
        out["roi"] = {"type": spec.roi.type, "describe": box.describe(), **box.to_dict(),
                      "bounds_min": [float(x) for x in c.min(axis=0)],
                      "bounds_max": [float(x) for x in c.max(axis=0)]}
    if view_masks:
        total = sum(int(m.size) for m in view_masks.values())
        kept = sum(int(m.sum()) for m in view_masks.values())
        parts = []
        if spec.masks is not None:
            parts.append(f"mask folder {spec.masks.path}")
        if box is not None and spec.roi.skip_outside_pixels:
            parts.append("pixels whose ray misses the roi")
        out["masks"] = {"views": len(view_masks), "kept_fraction": kept / max(1, total),
                        "source": " and ".join(parts)}
    return out


def roi_of_store(store) -> RoiBox | None:
    """The ROI box the import resolved for this store (None when the job has none)."""
    marker = store.marker("scene") or {}
    roi = marker.get("roi")
    return RoiBox.from_dict(roi) if roi else None


def filter_fused(points: np.ndarray, normals: np.ndarray, colors: np.ndarray, meta, view: int,
                 mask: np.ndarray | None, box: RoiBox | None):
    """Drop fused points of reference `view` that lie outside the ROI box or project onto a
    masked pixel of the view's working-size mask (H, W) bool (the fusion median can spread a
    depth a few pixels into a masked area). points/normals (M, 3) float32 world, colors (M, 3)."""
    keep = np.ones(len(points), bool)
    if box is not None and len(points):
        keep &= box.contains(points)
    if mask is not None and len(points) and not mask.all():
        T = np.asarray(meta.cam_T_world[view], np.float64)
        x = np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
        z = x[:, 2]
        p = x @ np.asarray(meta.K[view], np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(p[:, 0] / z)
            v = np.rint(p[:, 1] / z)
        H, W = mask.shape
        inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ok = np.zeros(len(points), bool)
        ok[inside] = mask[v[inside].astype(np.int64), u[inside].astype(np.int64)]
        keep &= ok
    if keep.all():
        return points, normals, colors
    return points[keep], normals[keep], colors[keep]
