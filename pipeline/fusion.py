"""Consistency fusion of per-view depth/normal maps into one oriented, coloured point cloud.

Owns the fusion math (Galliani et al. 2015, as used by the paper): per reference pixel, count the
source views whose maps agree within a reprojection, relative-depth and normal-angle tolerance,
keep pixels with enough agreeing views, and average the agreeing points, normals and colours.
It never opens files: maps and images arrive as array-likes (numpy or zarr arrays; only basic
slicing is used), read a block of reference rows at a time and only the bounding region of each
source view that the block projects into, so memory does not grow with the number of views.

Which views a reference is checked against: `fusion_views` picks, from every view that has maps
(reference views and the sources computed only at coarser stages for geometric consistency),
the reference's own source views first and then the views whose frusta overlap it most, so
scattered reference views (key frames, a video with a stride) still find agreeing views.
Coarser maps are upsampled to the same working resolution as the reference's.

Confidence: per reference pixel, `cost_confidence` maps the final PatchMatch cost (photometric
plus capped reprojection error, lower is better) to [0, 1], and fusion counts the agreeing
views (geometric agreement). A pixel survives the photometric mask when its cost confidence is
at least `FusionOptions.min_cost_confidence` and the geometric mask with
`min_consistent_views` agreeing views (PatchmatchNet-style photometric / geometric masks).

Duplicate policy: every reference view emits its own consistent pixels, each averaged with the
points its agreeing source views see at the projected pixel. No state is shared between reference
views (so views can be fused as independent tasks); a surface point seen by several reference
views is emitted once per view (Galliani-style), each time as an average, so the copies lie
within the tolerance of one another.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import cv2
import numpy as np
from scipy import ndimage

from patchflow.pipeline.camera import scale_intrinsics
from patchflow.pipeline.options import FusionOptions
from patchflow.pipeline.types import SceneMeta

log = logging.getLogger(__name__)

ArrayLike = Any  # numpy array or zarr array: anything that supports numpy basic slicing
MapsGetter = Callable[[int], "dict[str, ArrayLike] | None"]
ImageGetter = Callable[[int], ArrayLike]


# ---------------------------------------------------------------------------------------------
# upsampling + median filter, region by region
# ---------------------------------------------------------------------------------------------
def nearest_index(start: int, stop: int, n_out: int, n_in: int) -> np.ndarray:
    """Source indices (stop-start,) int64 of output pixels [start, stop) for a nearest resize
    from n_in to n_out pixels (pixel centres: out centre o maps to in index floor((o+0.5)*n_in/n_out))."""
    o = np.arange(start, stop, dtype=np.float64)
    idx = np.floor((o + 0.5) * (n_in / n_out)).astype(np.int64)
    return np.clip(idx, 0, n_in - 1)


def median_filter(img: np.ndarray, k: int) -> np.ndarray:
    """k x k median of a (h, w) float32 image, replicated borders (cv2 for k <= 5, else scipy)."""
    if k <= 1:
        return img
    img = np.ascontiguousarray(img, dtype=np.float32)
    if k in (3, 5):
        return cv2.medianBlur(img, k)
    return ndimage.median_filter(img, size=k, mode="nearest")


class ViewMaps:
    """Random access to one view's depth/normal maps at the fusion resolution.

    depth: array-like (h, w) float32, scene units, camera z, 0 where invalid.
    normal: array-like (3, h, w) float32 unit normals in this view's camera frame.
    out_hw: fusion resolution (H, W): the working image size when upsampling (nearest, then a
        median of `median_px`), else (h, w).
    `region(r0, r1, c0, c1)` returns exactly the pixels the whole-image filter would give there.
    """

    def __init__(self, depth: ArrayLike, normal: ArrayLike, out_hw: tuple[int, int], median_px: int,
                 score: ArrayLike | None = None):
        self.depth_arr = depth
        self.normal_arr = normal
        self.score_arr = score
        self.in_hw = (int(depth.shape[0]), int(depth.shape[1]))
        if tuple(normal.shape) != (3, *self.in_hw):
            raise ValueError(f"normal map shape {tuple(normal.shape)} does not match depth {self.in_hw}")
        self.out_hw = (int(out_hw[0]), int(out_hw[1]))
        self.median_px = int(median_px)
        self.resample = self.out_hw != self.in_hw or self.median_px > 1
        if score is not None and tuple(score.shape) != self.in_hw:
            raise ValueError(f"score map shape {tuple(score.shape)} does not match depth {self.in_hw}")

    def score_region(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray | None:
        """Final cost (r1-r0, c1-c0) float32 of an output box, nearest upsampled (no median);
        None without a score map."""
        if self.score_arr is None:
            return None
        H, W = self.out_hw
        h, w = self.in_hw
        ri = nearest_index(r0, r1, H, h)
        ci = nearest_index(c0, c1, W, w)
        a0, b0 = int(ri[0]), int(ci[0])
        block = np.asarray(self.score_arr[a0:int(ri[-1]) + 1, b0:int(ci[-1]) + 1], dtype=np.float32)
        return block[ri - a0][:, ci - b0]

    def region(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """Depth (r1-r0, c1-c0) float32 and normal (3, r1-r0, c1-c0) float32 of an output box."""
        H, W = self.out_hw
        h, w = self.in_hw
        if not self.resample:
            d = np.asarray(self.depth_arr[r0:r1, c0:c1], dtype=np.float32)
            n = np.asarray(self.normal_arr[:, r0:r1, c0:c1], dtype=np.float32)
            return d, n
        hk = self.median_px // 2
        pr0, pr1 = max(0, r0 - hk), min(H, r1 + hk)
        pc0, pc1 = max(0, c0 - hk), min(W, c1 + hk)
        ri = nearest_index(pr0, pr1, H, h)
        ci = nearest_index(pc0, pc1, W, w)
        a0, a1, b0, b1 = int(ri[0]), int(ri[-1]) + 1, int(ci[0]), int(ci[-1]) + 1
        ri -= a0
        ci -= b0
        d_in = np.asarray(self.depth_arr[a0:a1, b0:b1], dtype=np.float32)
        n_in = np.asarray(self.normal_arr[:, a0:a1, b0:b1], dtype=np.float32)
        d = d_in[ri][:, ci]  # padded rows x padded cols
        crop = (slice(r0 - pr0, r0 - pr0 + (r1 - r0)), slice(c0 - pc0, c0 - pc0 + (c1 - c0)))
        d = median_filter(d, self.median_px)[crop]
        n = np.stack([median_filter(n_in[c][ri][:, ci], self.median_px)[crop] for c in range(3)])
        norm = np.linalg.norm(n, axis=0)
        ok = (d > 0) & (norm > 1e-6)
        n = np.where(ok[None], n / np.maximum(norm, 1e-6)[None], 0.0).astype(np.float32)
        d = np.where(ok, d, 0.0).astype(np.float32)
        return d, n


def _affine(X: np.ndarray, A: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """A @ X + b for points X (3, M) (rows x, y, z), A (3, 3), b (3,), row by row: contiguous
    vector operations, no BLAS call (tiny inner dimensions make threaded gemm slow)."""
    out = np.empty_like(X)
    for r in range(3):
        o = out[r]
        np.multiply(X[0], A[r, 0], out=o)
        o += A[r, 1] * X[1]
        o += A[r, 2] * X[2]
        if b is not None:
            o += b[r]
    return out


class _Camera:
    """One view's camera at the fusion resolution (float64). Points are (3, M) arrays."""

    def __init__(self, meta: SceneMeta, view: int, out_hw: tuple[int, int]):
        H, W = (int(x) for x in meta.sizes[view])
        self.hw = out_hw
        self.work_hw = (H, W)
        self.K = scale_intrinsics(meta.K[view], out_hw[1] / W, out_hw[0] / H)
        self.K_inv = np.linalg.inv(self.K)
        T = np.asarray(meta.cam_T_world[view], dtype=np.float64)
        self.R = T[:3, :3].copy()
        self.t = T[:3, 3].copy()
        self.Rt = self.R.T.copy()
        self.C = -self.Rt @ self.t

    def to_cam(self, X_world: np.ndarray) -> np.ndarray:
        """(3, M) world -> (3, M) camera."""
        return _affine(X_world, self.R, self.t)

    def to_world(self, X_cam: np.ndarray) -> np.ndarray:
        """(3, M) camera -> (3, M) world."""
        return _affine(X_cam, self.Rt, self.C)

    def dir_to_world(self, n_cam: np.ndarray) -> np.ndarray:
        """Directions (3, M) camera -> world."""
        return _affine(n_cam, self.Rt)

    def backproject(self, u: np.ndarray, v: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Pixels (M,) and depths (M,) -> camera points (3, M)."""
        Ki = self.K_inv
        out = np.empty((3, len(d)))
        for r in range(3):
            out[r] = (Ki[r, 0] * u + Ki[r, 1] * v + Ki[r, 2]) * d
        return out

    def project(self, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera points (3, M) -> (u, v, z), each (M,); u, v undefined where z <= 0."""
        x, y, z = X_cam
        zs = np.where(z > 1e-12, z, 1.0)
        K = self.K
        u = (K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / zs
        v = (K[1, 0] * x + K[1, 1] * y + K[1, 2] * z) / zs
        return u, v, z


def _image_colors(get_image: ImageGetter | None, cam: _Camera, view: int, u: np.ndarray,
                  v: np.ndarray) -> np.ndarray:
    """RGB (3, M) float64 of integer fusion pixels (u, v) of `view`, read from its working image
    (bounding region only); zeros without an image getter."""
    if get_image is None or len(u) == 0:
        return np.zeros((3, len(u)))
    H, W = cam.work_hw
    Hf, Wf = cam.hw
    if (Hf, Wf) != (H, W):  # fusion pixel centre -> working pixel (nearest)
        v = np.clip(np.floor((v + 0.5) * H / Hf).astype(np.int64), 0, H - 1)
        u = np.clip(np.floor((u + 0.5) * W / Wf).astype(np.int64), 0, W - 1)
    img = get_image(view)
    r0, r1, c0, c1 = int(v.min()), int(v.max()) + 1, int(u.min()), int(u.max()) + 1
    block = np.asarray(img[r0:r1, c0:c1])
    return block[v - r0, u - c0].T.astype(np.float64)


# ---------------------------------------------------------------------------------------------
# fusion
# ---------------------------------------------------------------------------------------------
@dataclass
class FusedChunk:
    """Result of one block of reference rows [r0, r1) at the fusion resolution.

    depth: (r1-r0, W) float32 filtered reference depth (after upsampling + median), 0 = none.
    normal: (3, r1-r0, W) float32 filtered reference normals, reference camera frame.
    keep: (r1-r0, W) bool pixels kept by fusion (geometric and photometric masks).
    points / normals: (M, 3) float32 world frame; colors: (M, 3) uint8 RGB (M = keep.sum()).
    consistent: (r1-r0, W) uint8 agreeing views per pixel (geometric agreement), 0 = no depth.
    cost_confidence: (r1-r0, W) float32 in [0, 1] from the final cost (`cost_confidence`), 0 where
        there is no depth; None when the maps carry no score or no score_max was given.
    """

    r0: int
    r1: int
    depth: np.ndarray
    normal: np.ndarray
    keep: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    consistent: np.ndarray | None = None
    cost_confidence: np.ndarray | None = None


#: Views whose optical axes differ from the reference's by more than this never count as
#: overlapping (they see the other side of the object; fusion would reject them anyway).
MAX_VIEW_ANGLE_DEG = 80.0
#: At most this many views (nearest camera centres) are tested for overlap per reference.
CANDIDATE_POOL = 64


def view_overlap(meta: SceneMeta, ref: int, candidates: list[int], grid: tuple[int, int] = (6, 8),
                 num_depths: int = 3) -> np.ndarray:
    """How much of `ref`'s viewing frustum each candidate view sees: (C,) float64 in [0, 1].

    Samples a grid (rows, cols) of reference pixels at `num_depths` depths spaced geometrically
    over the reference's depth range (meta.depth_ranges), and counts the fraction that projects
    in front of and inside each candidate's working image. Only cameras are used (no maps), so
    the planner and the fusion step get the same answer. 0 for candidates whose optical axis is
    more than MAX_VIEW_ANGLE_DEG from the reference's.
    """
    cand = np.asarray(candidates, dtype=np.int64)
    if len(cand) == 0:
        return np.zeros(0)
    H, W = (int(x) for x in meta.sizes[ref])
    gr, gc = grid
    v, u = np.meshgrid((np.arange(gr) + 0.5) * H / gr - 0.5, (np.arange(gc) + 0.5) * W / gc - 0.5, indexing="ij")
    d0, d1 = (float(x) for x in meta.depth_ranges[ref])
    d0 = max(d0, 1e-6)
    d1 = max(d1, d0 * (1 + 1e-6))
    depths = np.geomspace(d0, d1, num_depths)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # 3 x G pixels
    rays = np.linalg.inv(np.asarray(meta.K[ref], dtype=np.float64)) @ rays
    X_ref = (rays[:, None, :] * depths[None, :, None]).reshape(3, -1)  # 3 x P, reference camera
    T_ref = np.asarray(meta.cam_T_world[ref], dtype=np.float64)
    X_world = T_ref[:3, :3].T @ (X_ref - T_ref[:3, 3:4])
    T = np.asarray(meta.cam_T_world, dtype=np.float64)[cand]  # C x 4 x 4
    X_c = np.einsum("cij,jp->cip", T[:, :3, :3], X_world) + T[:, :3, 3:4]  # C x 3 x P
    K = np.asarray(meta.K, dtype=np.float64)[cand]
    z = X_c[:, 2]
    zs = np.where(z > 1e-12, z, 1.0)
    uv = np.einsum("cij,cjp->cip", K[:, :2, :], X_c) / zs[:, None]  # C x 2 x P
    hw = np.asarray(meta.sizes, dtype=np.float64)[cand]  # C x 2 (H, W)
    inside = ((z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < hw[:, 1:2] - 0.5)
              & (uv[:, 1] >= -0.5) & (uv[:, 1] < hw[:, 0:1] - 0.5))
    frac = inside.mean(axis=1)
    cos = np.einsum("ci,i->c", T[:, 2, :3], T_ref[2, :3])  # optical axes (rows z of R), world frame
    return np.where(cos >= math.cos(math.radians(MAX_VIEW_ANGLE_DEG)), frac, 0.0)


def fusion_views(meta: SceneMeta, ref: int, with_maps, max_views: int, min_overlap: float) -> list[int]:
    """The views `ref` is fused against: its source views that have maps (pair order), then the
    other views with maps by decreasing `view_overlap` (at least `min_overlap`), at most
    `max_views` in all. `with_maps`: every view that has (or will have) maps."""
    have = {int(j) for j in with_maps} - {int(ref)}
    first = [j for j in meta.sources(ref) if j in have][:max_views]
    rest = sorted(have - set(first))
    extra: list[int] = []
    if len(rest) > CANDIDATE_POOL:  # long sequences: only the nearest cameras can overlap much
        T = np.asarray(meta.cam_T_world, dtype=np.float64)
        centres = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
        dist = np.linalg.norm(centres[rest] - centres[int(ref)], axis=1)
        rest = sorted(rest[i] for i in np.argsort(dist, kind="stable")[:CANDIDATE_POOL])
    if rest and len(first) < max_views:
        ov = view_overlap(meta, ref, rest)
        order = np.argsort(-ov, kind="stable")
        extra = [rest[i] for i in order if ov[i] >= min_overlap][: max_views - len(first)]
    return first + extra


def cost_confidence(score: np.ndarray, score_max: float) -> np.ndarray:
    """Confidence (same shape) float32 in [0, 1] of a final PatchMatch cost: 1 - score / S_max,
    clipped (score: visibility-weighted photometric cost in [0, S_max] plus the weighted, capped
    reprojection error; S_max = PatchMatchOptions.score_max)."""
    return np.clip(1.0 - np.asarray(score, dtype=np.float32) / float(score_max), 0.0, 1.0).astype(np.float32)


def fusion_size(meta: SceneMeta, view: int, map_hw: tuple[int, int], options: FusionOptions) -> tuple[int, int]:
    """Resolution (H, W) at which `view` is fused: its working size when options.upsample_median,
    else the size of its maps."""
    if options.upsample_median:
        return int(meta.sizes[view][0]), int(meta.sizes[view][1])
    return int(map_hw[0]), int(map_hw[1])


def _open_view(meta: SceneMeta, view: int, get_maps: MapsGetter, options: FusionOptions):
    try:
        maps = get_maps(view)
    except KeyError:
        maps = None
    if maps is None:
        return None
    d, n = maps["depth"], maps["normal"]
    hw = fusion_size(meta, view, (int(d.shape[0]), int(d.shape[1])), options)
    k = options.median_kernel_px if options.upsample_median else 1
    return ViewMaps(d, n, hw, k, score=maps.get("score")), _Camera(meta, view, hw)


def iter_fuse_view(ref: int, meta: SceneMeta, get_maps: MapsGetter, get_image: ImageGetter | None,
                   options: FusionOptions, sources: list[int] | None = None,
                   score_max: float | None = None) -> Iterator[FusedChunk]:
    """Fuse reference view `ref` block by block (options.rows_per_chunk rows); see `fuse_view`.

    score_max: PatchMatchOptions.score_max of the maps; with it (and a 'score' map of `ref`)
    chunks carry the cost confidence and fusion applies options.min_cost_confidence.
    """
    opened = _open_view(meta, ref, get_maps, options)
    if opened is None:
        raise KeyError(f"no maps for reference view {ref}")
    ref_maps, ref_cam = opened
    srcs = meta.sources(ref) if sources is None else [int(s) for s in sources]
    src_views = []
    for j in srcs:
        if j == ref:
            continue
        o = _open_view(meta, j, get_maps, options)
        if o is not None:
            src_views.append((j, *o))
    Hf, Wf = ref_cam.hw
    cos_max = math.cos(math.radians(options.max_normal_deg))
    step = options.rows_per_chunk
    for r0 in range(0, Hf, step):
        r1 = min(Hf, r0 + step)
        D, N = ref_maps.region(r0, r1, 0, Wf)
        conf = None
        if score_max is not None:
            S = ref_maps.score_region(r0, r1, 0, Wf)
            if S is not None:
                conf = np.where(D > 0, cost_confidence(S, score_max), 0.0).astype(np.float32)
        vv, uu = np.nonzero(D > 0)
        d = D[vv, uu].astype(np.float64)
        u = uu.astype(np.float64)
        v = (vv + r0).astype(np.float64)
        X_world = ref_cam.to_world(ref_cam.backproject(u, v, d))
        n_world = ref_cam.dir_to_world(N[:, vv, uu].astype(np.float64))  # (3, M)
        count = np.zeros(len(d), dtype=np.int32)
        pts_sum = X_world.copy()
        nrm_sum = n_world.copy()
        col_sum = _image_colors(get_image, ref_cam, ref, uu, vv + r0)
        for j, maps_j, cam_j in src_views:
            if len(d) == 0:
                break
            hit = _source_agreement(maps_j, cam_j, ref_cam, X_world, n_world, u, v, d, options, cos_max)
            if hit is None:
                continue
            a, X_agree, n_agree, u_agree, v_agree = hit
            count[a] += 1
            pts_sum[:, a] += X_agree
            nrm_sum[:, a] += n_agree
            if get_image is not None:
                col_sum[:, a] += _image_colors(get_image, cam_j, j, u_agree, v_agree)
        yield _fused_chunk(r0, r1, D, N, vv, uu, count, pts_sum, nrm_sum, col_sum, conf, options)


def _source_agreement(maps_j: ViewMaps, cam_j: _Camera, ref_cam: _Camera, X_world: np.ndarray,
                      n_world: np.ndarray, u: np.ndarray, v: np.ndarray, d: np.ndarray,
                      options: FusionOptions, cos_max: float):
    """Which of the M reference points X_world (3, M) (pixels u, v (M,), depths d (M,), normals
    n_world (3, M), world frame) source view j confirms: its depth at the projected pixel,
    back-projected and projected into the reference, lands within max_reprojection_px and
    max_relative_depth, and its normal within max_normal_deg (cos_max). Returns None when it
    confirms none, else (indices a (K,) into M, the source's points (3, K) and normals (3, K)
    in the world frame, its pixels u, v (K,) int64)."""
    uj, vj, zj = cam_j.project(cam_j.to_cam(X_world))
    hj, wj = cam_j.hw
    ui = np.rint(uj)
    vi = np.rint(vj)
    inside = (zj > 0) & (ui >= 0) & (ui < wj) & (vi >= 0) & (vi < hj)
    idx = np.nonzero(inside)[0]
    if len(idx) == 0:
        return None
    ui = ui[idx].astype(np.int64)
    vi = vi[idx].astype(np.int64)
    a0, a1, b0, b1 = int(vi.min()), int(vi.max()) + 1, int(ui.min()), int(ui.max()) + 1
    Dj, Nj = maps_j.region(a0, a1, b0, b1)
    dj = Dj[vi - a0, ui - b0].astype(np.float64)
    has = dj > 0
    idx, ui, vi, dj = idx[has], ui[has], vi[has], dj[has]
    if len(idx) == 0:
        return None
    Xj_world = cam_j.to_world(cam_j.backproject(ui.astype(np.float64), vi.astype(np.float64), dj))
    pu, pv, pz = ref_cam.project(ref_cam.to_cam(Xj_world))
    reproj = np.hypot(pu - u[idx], pv - v[idx])
    rel = np.abs(pz - d[idx]) / d[idx]
    nj_world = cam_j.dir_to_world(Nj[:, vi - a0, ui - b0].astype(np.float64))
    cos = np.einsum("km,km->m", nj_world, n_world[:, idx])
    agree = (pz > 0) & (reproj < options.max_reprojection_px) & (rel < options.max_relative_depth) & (
        cos > cos_max
    )
    if not agree.any():
        return None
    return idx[agree], Xj_world[:, agree], nj_world[:, agree], ui[agree], vi[agree]


def _fused_chunk(r0: int, r1: int, D: np.ndarray, N: np.ndarray, vv: np.ndarray, uu: np.ndarray,
                 count: np.ndarray, pts_sum: np.ndarray, nrm_sum: np.ndarray, col_sum: np.ndarray,
                 conf: np.ndarray | None, options: FusionOptions) -> FusedChunk:
    """The FusedChunk of rows r0:r1 from the per-pixel sums over the reference and its
    confirming sources (pixels vv (within the chunk), uu; count of confirming sources): pixels
    confirmed by min_consistent_views (and of cost confidence >= min_cost_confidence) give the
    mean point, normal and colour."""
    keep_pix = count >= options.min_consistent_views
    if conf is not None and options.min_cost_confidence > 0:
        keep_pix &= conf[vv, uu] >= options.min_cost_confidence
    w = (count[keep_pix] + 1).astype(np.float64)
    points = np.ascontiguousarray((pts_sum[:, keep_pix] / w).T, dtype=np.float32)
    nrm = nrm_sum[:, keep_pix]
    nrm = np.ascontiguousarray((nrm / np.maximum(np.sqrt(np.einsum("km,km->m", nrm, nrm)), 1e-12)).T,
                               dtype=np.float32)
    colors = np.ascontiguousarray(np.clip(np.rint(col_sum[:, keep_pix] / w), 0, 255).T, dtype=np.uint8)
    keep = np.zeros(D.shape, dtype=bool)
    keep[vv[keep_pix], uu[keep_pix]] = True
    consistent = np.zeros(D.shape, dtype=np.uint8)
    consistent[vv, uu] = np.minimum(count, 255).astype(np.uint8)
    return FusedChunk(r0, r1, D, N, keep, points, nrm, colors, consistent, conf)


def fuse_view(ref: int, meta: SceneMeta, get_maps: MapsGetter, get_image: ImageGetter | FusionOptions | None = None,
              options: FusionOptions | None = None, sources: list[int] | None = None,
              score_max: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fused points of one reference view.

    ref: reference view index into `meta`; its sources are `meta.sources(ref)` unless given.
    get_maps(view) -> {'depth': (h, w) float32 scene units, 0 = none; 'normal': (3, h, w) float32,
        view camera frame; optional 'score': (h, w) float32 final cost} at any stage resolution
        (array-likes; None or KeyError = missing view, skipped as a source).
    sources: views to check against (default meta.sources(ref); see `fusion_views`).
    score_max: enables the photometric mask (options.min_cost_confidence), see iter_fuse_view.
    get_image(view) -> (H, W, 3) uint8 RGB working image (array-like), or None for black colours.
    Returns points (M, 3) float32 world frame, normals (M, 3) float32 unit, world frame, facing
    the reference camera, colors (M, 3) uint8 RGB. Also accepts (ref, meta, get_maps, options).
    """
    if isinstance(get_image, FusionOptions):
        get_image, options = None, get_image
    options = options or FusionOptions()
    pts, nrm, col = [], [], []
    for chunk in iter_fuse_view(ref, meta, get_maps, get_image, options, sources, score_max):
        pts.append(chunk.points)
        nrm.append(chunk.normals)
        col.append(chunk.colors)
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(col)


def consistency_mask(ref: int, meta: SceneMeta, get_maps: MapsGetter, options: FusionOptions | None = None,
                     sources: list[int] | None = None, score_max: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Filtered maps of one view at the fusion resolution (H, W), as fusion sees them.

    Returns depth (H, W) float32 and normal (3, H, W) float32 (after upsampling + median, before
    consistency), and keep (H, W) bool: pixels fusion keeps.
    """
    d, n, k = [], [], []
    for chunk in iter_fuse_view(ref, meta, get_maps, None, options or FusionOptions(), sources, score_max):
        d.append(chunk.depth)
        n.append(chunk.normal)
        k.append(chunk.keep)
    return np.concatenate(d), np.concatenate(n, axis=1), np.concatenate(k)


def fusion_input_maps(ref: int, meta: SceneMeta, get_maps: MapsGetter, options: FusionOptions | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) float32 and normal (3, H, W) float32 of one view at the fusion resolution,
    as fusion reads them (upsampling + median), without any consistency check."""
    opened = _open_view(meta, ref, get_maps, options or FusionOptions())
    if opened is None:
        raise KeyError(f"no maps for view {ref}")
    maps, cam = opened
    return maps.region(0, cam.hw[0], 0, cam.hw[1])


@dataclass
class FusedView:
    """Everything fusion produces for one reference view (whole view, fusion resolution H x W).

    points / normals (M, 3) float32 world, colors (M, 3) uint8; keep (H, W) bool;
    consistent (H, W) uint8 agreeing views; cost_confidence (H, W) float32 or None;
    confidence (H, W) float32 in [0, 1]: cost confidence (1 without one) times
    min(1, consistent / options.min_consistent_views); pixels: reference pixels with a depth
    (after upsampling + median), the pixels fusion could keep.
    """

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    keep: np.ndarray
    consistent: np.ndarray
    cost_confidence: np.ndarray | None
    confidence: np.ndarray
    pixels: int


def fuse_view_full(ref: int, meta: SceneMeta, get_maps: MapsGetter, get_image: ImageGetter | None,
                   options: FusionOptions, sources: list[int] | None = None,
                   score_max: float | None = None) -> FusedView:
    """`fuse_view` plus the per-pixel masks and confidence of the reference view."""
    chunks = list(iter_fuse_view(ref, meta, get_maps, get_image, options, sources, score_max))
    cat = np.concatenate
    keep = cat([c.keep for c in chunks])
    consistent = cat([c.consistent for c in chunks])
    conf_cost = None if chunks[0].cost_confidence is None else cat([c.cost_confidence for c in chunks])
    geo = np.minimum(1.0, consistent.astype(np.float32) / float(options.min_consistent_views))
    confidence = (geo if conf_cost is None else geo * conf_cost).astype(np.float32)
    return FusedView(cat([c.points for c in chunks]), cat([c.normals for c in chunks]),
                     cat([c.colors for c in chunks]), keep, consistent, conf_cost, confidence,
                     int(sum(np.count_nonzero(c.depth > 0) for c in chunks)))
