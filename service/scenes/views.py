"""View selection and per-view depth ranges: pure functions of camera and sparse-point arrays.

Owns the rules that pick each reference view's source views (shared sparse points with a
minimum triangulation angle, else a camera-geometry prior; or an MVSNet pair list) and that
derive a depth range per view from the sparse points it sees, with every tuning number in
`ViewSelectionOptions`. No file access and no error messages about files: the readers
(`reader.py`) turn a missing range into a PatchflowInputError naming the file.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from typing import Literal

from pydantic import Field, model_validator

from patchflow.pipeline.camera import camera_center
from patchflow.pipeline.options import FrozenModel

__all__ = [
    "ViewSelectionOptions",
    "SelectionMode",
    "capture_order",
    "clamp_depth_ranges",
    "covisible_sources",
    "geometric_scores",
    "select_source_views",
    "sequence_sources",
    "sparse_depth_ranges",
]

#: how source views are chosen: "covisibility" (shared sparse points, patchflow's rule for
#: unordered photo sets), "sequence" (capture order first, `sequence_sources`), "auto"
#: (sequence when the image names carry frame numbers, `capture_order`, else covisibility)
SelectionMode = Literal["auto", "covisibility", "sequence"]

# Work budgets (memory, not results): shared observations per angle chunk, co-visibility
# entries per block of views, fallback scores per block of views.
_ANGLE_CHUNK = 1 << 21
_COVIS_BLOCK = 1 << 22
_GEOMETRIC_BLOCK = 1 << 21


class ViewSelectionOptions(FrozenModel):
    """Source-view selection and sparse depth ranges of an imported scene (the numbers COLMAP
    keeps with its `mvs/model.cc` view selection). Defaults are patchflow's rules."""

    min_triangulation_angle_deg: float = Field(
        1.0,
        ge=0.0,
        lt=90.0,
        description="A source is dropped when the triangulation angle at the shared sparse "
        "points (the percentile below), or without points (and in sequence selection's baseline "
        "check) at the reference's axis point, is under this, degrees.",
    )
    triangulation_angle_percentile: float = Field(
        75.0,
        ge=0.0,
        le=100.0,
        description="Percentile of a view pair's triangulation angles (over its shared sparse "
        "points, linear interpolation) compared with min_triangulation_angle_deg.",
    )
    prior_angle_deg: float = Field(
        10.0,
        gt=0.0,
        lt=90.0,
        description="Geometric fallback (views without shared points): the triangulation angle "
        "at the reference's axis point that scores best, degrees.",
    )
    prior_sigma_below_deg: float = Field(
        5.0, gt=0.0, description="Gaussian width of the fallback score below prior_angle_deg, degrees."
    )
    prior_sigma_above_deg: float = Field(
        15.0, gt=0.0, description="Gaussian width of the fallback score above prior_angle_deg, degrees."
    )
    depth_percentiles: tuple[float, float] = Field(
        (1.0, 99.0),
        description="Percentiles of a view's sparse point depths that bound its depth range.",
    )
    depth_widen: tuple[float, float] = Field(
        (0.75, 1.25),
        description="Factors applied to the low and high depth percentile (margin for surfaces "
        "the sparse points miss).",
    )
    min_points_for_range: int = Field(
        5,
        ge=1,
        description="Below this many observed points in front of a view, its range is taken "
        "from every sparse point that projects into the image.",
    )
    min_depth_fraction: float = Field(
        1e-3,
        gt=0.0,
        lt=1.0,
        description="A view's depth min is raised to at least this fraction of its max "
        "(max/min at most 1/fraction).",
    )

    sequence_window: int = Field(
        8,
        ge=1,
        description="Sequence selection: the candidates of a view whose sparse points are few or "
        "clustered are the views up to this many places before or after it in capture order.",
    )
    sequence_max_angle_deg: float = Field(
        45.0,
        gt=0.0,
        le=90.0,
        description="Sequence selection: a source is dropped when that angle is over this, degrees.",
    )
    sequence_target_angle_deg: float = Field(
        5.0,
        gt=0.0,
        lt=90.0,
        description="Sequence selection without dense points: among neighbours sharing as many "
        "points, the triangulation angle that scores best, degrees (Gaussian widths "
        "prior_sigma_below_deg / prior_sigma_above_deg).",
    )
    sequence_max_axis_angle_deg: float = Field(
        60.0,
        gt=0.0,
        le=90.0,
        description="Sequence selection: a source whose optical axis turns more than this from the "
        "reference's is dropped, degrees.",
    )
    dense_min_points: int = Field(
        100,
        ge=1,
        description="Sequence selection: a view observing at least this many sparse points, spread "
        "over dense_min_coverage of its image, ranks its sources by shared points.",
    )
    dense_min_coverage: float = Field(
        0.5,
        ge=0.0,
        le=1.0,
        description="Fraction of a 4 x 4 grid over the image that a view's observations must "
        "reach to count as well spread (without intrinsics the spread is not checked).",
    )

    @model_validator(mode="after")
    def _check(self) -> ViewSelectionOptions:
        lo, hi = self.depth_percentiles
        if not 0.0 <= lo < hi <= 100.0:
            raise ValueError(f"depth_percentiles must satisfy 0 <= low < high <= 100, got {self.depth_percentiles}")
        if not 0.0 < self.depth_widen[0] <= self.depth_widen[1]:
            raise ValueError(f"depth_widen must satisfy 0 < low <= high, got {self.depth_widen}")
        return self


DEFAULT_OPTIONS = ViewSelectionOptions()


def _incidence(obs_view: np.ndarray, obs_point: np.ndarray, N: int, P: int) -> sp.csr_matrix:
    """(N, P) int64 CSR view x point incidence: 1 where the view observes the point (repeated
    observations of one point in one view count once), column indices sorted per row."""
    A = sp.csr_matrix(
        (np.ones(obs_view.size, np.int64), (obs_view, obs_point)), shape=(N, P)
    )
    A.sum_duplicates()
    A.data[:] = 1
    return A


def _percentile_angles(keys: np.ndarray, A: sp.csr_matrix, points: np.ndarray, centers: np.ndarray, q: float):
    """q-th percentile (degrees, linear interpolation as numpy.percentile) of the triangulation
    angles of the sparse points shared by each view pair key = a * N + b (a < b).

    A: (N, P) view x point incidence; points: (P, 3) world; centers: (N, 3) world.

    Works through the pairs in chunks of about 2M shared observations (bounded memory).
    """
    N = A.shape[0]
    out = np.zeros(keys.size)
    if keys.size == 0:
        return out
    a_all, b_all = keys // N, keys % N
    nnz = np.diff(A.indptr)
    cost = np.cumsum(np.minimum(nnz[a_all], nnz[b_all]))
    budget = _ANGLE_CHUNK
    frac_q = q / 100.0
    c0 = 0
    while c0 < keys.size:
        base = cost[c0 - 1] if c0 else 0
        c1 = max(c0 + 1, int(np.searchsorted(cost, base + budget, side="right")))
        a, b = a_all[c0:c1], b_all[c0:c1]
        shared = A[a].multiply(A[b]).tocsr()  # row k: the points views a[k] and b[k] both see
        shared.sort_indices()
        counts = np.diff(shared.indptr)
        pair_of = np.repeat(np.arange(c1 - c0), counts)
        X = points[shared.indices]
        ra = X - centers[a[pair_of]]
        rb = X - centers[b[pair_of]]
        cosang = (ra * rb).sum(-1) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1) + 1e-30)
        ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        ang = ang[np.lexsort((ang, pair_of))]
        gs = shared.indptr[:-1].astype(np.int64)
        pos = gs + frac_q * (counts - 1)  # linear interpolation, as numpy.percentile
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, gs + counts - 1)
        frac = pos - lo
        out[c0:c1] = ang[lo] * (1 - frac) + ang[hi] * frac
        c0 = c1
    return out


class _PairAngles:
    """Percentile triangulation angle of view pairs (keys a * N + b, a < b), each computed
    once, when first asked for (`_percentile_angles`)."""

    def __init__(self, A: sp.csr_matrix, points: np.ndarray, centers: np.ndarray, q: float):
        self.A, self.points, self.centers, self.q = A, points, centers, q
        self.keys = np.zeros(0, np.int64)  # sorted
        self.vals = np.zeros(0)

    def __call__(self, keys: np.ndarray) -> np.ndarray:
        uk = np.unique(keys)
        new = uk[~np.isin(uk, self.keys, assume_unique=True)]
        if new.size:
            vals = _percentile_angles(new, self.A, self.points, self.centers, self.q)
            k = np.concatenate([self.keys, new])
            o = np.argsort(k, kind="stable")
            self.keys, self.vals = k[o], np.concatenate([self.vals, vals])[o]
        return self.vals[np.searchsorted(self.keys, keys)]


def covisible_sources(
    obs_view: np.ndarray,
    obs_point: np.ndarray,
    points: np.ndarray,
    centers: np.ndarray,
    S: int,
    options: ViewSelectionOptions = DEFAULT_OPTIONS,
):
    """(pairs (N,S) int64 -1 padded, scores (N,S) float64): per view the S views sharing the
    most sparse points (ties by lower index) among those whose shared points' percentile
    triangulation angle is at least `options.min_triangulation_angle_deg`; score = shared points.

    obs_view, obs_point: (O,) int64 view and point index of each observation (repeats count
    once); points: (P, 3) world; centers: (N, 3) camera centres, world.

    Scales with the pairs looked at, not with the track lengths squared: shared-point counts
    come from a sparse (view x point) incidence product, in blocks of views, and the angle
    percentile is computed only for the best-counted candidates of each view (more when some
    fail the angle test), never for every co-visible pair.
    """
    N = centers.shape[0]
    pairs = np.full((N, S), -1, dtype=np.int64)
    scores = np.zeros((N, S))
    if obs_view.size == 0 or S < 1:
        return pairs, scores
    A = _incidence(obs_view, obs_point, N, points.shape[0])
    AT = A.T.tocsr()
    pair_angle = _PairAngles(A, points, centers, options.triangulation_angle_percentile)
    block = max(1, _COVIS_BLOCK // N)
    min_deg = options.min_triangulation_angle_deg
    for r0 in range(0, N, block):
        r1 = min(N, r0 + block)
        C = (A[r0:r1] @ AT).tocoo()  # shared points of views r0..r1-1 with every view
        rows = C.row.astype(np.int64) + r0
        cols = C.col.astype(np.int64)
        cnt = C.data.astype(np.float64)
        ok = rows != cols
        rows, cols, cnt = rows[ok], cols[ok], cnt[ok]
        o = np.lexsort((cols, -cnt, rows))  # by row, most shared first, ties by index
        rows, cols, cnt = rows[o], cols[o], cnt[o]
        nb = r1 - r0
        bounds = np.searchsorted(rows, np.arange(r0, r1 + 1))
        ptr, end = bounds[:-1].copy(), bounds[1:]
        passed = np.zeros(nb, np.int64)
        tried = np.zeros(nb, np.int64)
        active = np.flatnonzero(ptr < end)
        while active.size:
            # Next candidates of each unfinished view: as many as it still needs, doubling
            # with every round in which some failed (few rounds, bounded extra work).
            take = np.minimum(end[active] - ptr[active], np.maximum(S - passed[active], tried[active]))
            first = np.repeat(ptr[active], take)
            within = np.arange(take.sum()) - np.repeat(np.cumsum(take) - take, take)
            idx = first + within
            r, c = rows[idx], cols[idx]
            good = pair_angle(np.minimum(r, c) * N + np.maximum(r, c)) >= min_deg
            # rank of each good candidate among its view's good ones of this round
            seg = np.repeat(np.arange(active.size), take)
            csum = np.cumsum(good)
            seg_start = np.cumsum(take) - take
            before = np.where(seg_start > 0, csum[np.maximum(seg_start - 1, 0)], 0)
            rank = csum - before[seg] - 1
            slot = passed[active][seg] + rank
            put = good & (slot < S)
            pairs[r[put], slot[put]] = c[put]
            scores[r[put], slot[put]] = cnt[idx[put]]
            passed[active] += np.bincount(seg[put], minlength=active.size)
            ptr[active] += take
            tried[active] += take
            active = active[(passed[active] < S) & (ptr[active] < end[active])]
    return pairs, scores


def geometric_scores(
    cam_T_world: np.ndarray,
    depth_ranges: np.ndarray | None,
    rows: np.ndarray | None = None,
    options: ViewSelectionOptions = DEFAULT_OPTIONS,
) -> np.ndarray:
    """(R,N) view-selection scores from camera geometry alone (no sparse points), R = len(rows)
    (all views by default).

    cam_T_world: (N, 4, 4); depth_ranges: (N, 2) scene units or None (then the median
    distance between camera centres stands in for the depth).
    score = overlap * exp(-(theta - prior)^2 / (2 sigma^2)) with theta the triangulation
    angle at a point on the reference view's optical axis at its mean scene depth, overlap =
    cos of the angle between the optical axes (0 beyond 90 degrees), prior =
    `options.prior_angle_deg` (10), sigma `prior_sigma_below_deg` (5) below it,
    `prior_sigma_above_deg` (15) above; 0 when theta < `min_triangulation_angle_deg` (1)
    and for the view itself.
    """
    N = cam_T_world.shape[0]
    rows = np.arange(N) if rows is None else np.asarray(rows, dtype=np.int64)
    R = cam_T_world[:, :3, :3]
    C = -np.einsum("nji,nj->ni", R, cam_T_world[:, :3, 3])  # camera centres (N,3)
    z = cam_T_world[:, 2, :3]  # optical axes in world (N,3)
    if depth_ranges is not None:
        depth = depth_ranges.mean(axis=1)
    else:
        sub = C[:: max(1, N // 256)]
        dists = np.linalg.norm(sub[:, None] - sub[None], axis=-1)
        depth = np.full(N, np.median(dists[dists > 0]) if np.any(dists > 0) else 1.0)
    target = C[rows] + z[rows] * depth[rows, None]  # a scene point ahead of each reference camera
    ra = (target - C[rows])[:, None, :]
    rb = target[:, None, :] - C[None, :, :]
    cosang = (ra * rb).sum(-1) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1) + 1e-30)
    theta = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    overlap = np.clip(z[rows] @ z.T, 0.0, 1.0)
    prior = options.prior_angle_deg
    sigma = np.where(theta < prior, options.prior_sigma_below_deg, options.prior_sigma_above_deg)
    score = overlap * np.exp(-((theta - prior) ** 2) / (2 * sigma**2))
    score[theta < options.min_triangulation_angle_deg] = 0.0
    score[np.arange(len(rows)), rows] = 0.0
    return score


def _top_per_row(rows, cols, vals, N: int, S: int):
    """(pairs (N,S) -1 padded, scores (N,S)): the S largest positive vals of each row."""
    pairs = np.full((N, S), -1, dtype=np.int64)
    scores = np.zeros((N, S))
    ok = (vals > 0) & (rows != cols)
    rows, cols, vals = rows[ok], cols[ok], vals[ok]
    if rows.size == 0:
        return pairs, scores
    o = np.lexsort((cols, -vals, rows))  # by row, best first, ties by index
    rows, cols, vals = rows[o], cols[o], vals[o]
    first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    rank = np.arange(rows.size) - np.repeat(first, np.diff(np.r_[first, rows.size]))
    m = rank < S
    pairs[rows[m], rank[m]] = cols[m]
    scores[rows[m], rank[m]] = vals[m]
    return pairs, scores


def capture_order(names: list[str]) -> np.ndarray | None:
    """(N,) int64 frame numbers of image names whose stems end in digits ('00012.png',
    'templeSR0003.png', 'frame_7.jpg'), or None when some name has none or two share one (not
    an ordered capture)."""
    nums = []
    for name in names:
        stem = name.rsplit("/", 1)[-1].rsplit(".", 1)[0]
        digits = len(stem) - len(stem.rstrip("0123456789"))
        if digits == 0:
            return None
        nums.append(int(stem[-digits:]))
    out = np.asarray(nums, dtype=np.int64)
    return out if np.unique(out).size == out.size else None


def _pair_geometry(cam_T_world: np.ndarray, depth: np.ndarray, r: np.ndarray, c: np.ndarray):
    """(theta (M,) degrees, axis_cos (M,)) of view pairs (r[m], c[m]): the triangulation angle
    at the point on r's optical axis at depth[r] (scene units) and the cosine between the
    two optical axes. cam_T_world: (N, 4, 4)."""
    R = cam_T_world[:, :3, :3]
    C = -np.einsum("nji,nj->ni", R, cam_T_world[:, :3, 3])  # camera centres (N,3), world
    z = cam_T_world[:, 2, :3]  # optical axes (N,3), world
    target = C[r] + z[r] * depth[r, None]
    ra, rb = target - C[r], target - C[c]
    cosang = (ra * rb).sum(-1) / (np.linalg.norm(ra, axis=-1) * np.linalg.norm(rb, axis=-1) + 1e-30)
    return np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))), (z[r] * z[c]).sum(-1)


def _dense_views(cam_T_world, K, sizes, points3d, obs_view, obs_point, options) -> np.ndarray:
    """(N,) bool: views observing at least `dense_min_points` sparse points that cover at least
    `dense_min_coverage` of a 4 x 4 grid over the image (coverage unchecked when K is None).
    K: (N, 3, 3) at the resolution of sizes (N, 2) (H, W)."""
    N = cam_T_world.shape[0]
    counts = np.bincount(obs_view, minlength=N)
    dense = counts >= options.dense_min_points
    if K is None or sizes is None or obs_view.size == 0:
        return dense
    T = cam_T_world[obs_view]
    X = np.einsum("oij,oj->oi", T[:, :3, :3], points3d[obs_point]) + T[:, :3, 3]
    uv = np.einsum("oij,oj->oi", K[obs_view], X)
    z = np.maximum(uv[:, 2], 1e-12)
    h, w = sizes[obs_view, 0], sizes[obs_view, 1]
    gx = np.clip((uv[:, 0] / z / w * 4).astype(np.int64), 0, 3)
    gy = np.clip((uv[:, 1] / z / h * 4).astype(np.int64), 0, 3)
    cells = np.unique(obs_view * 16 + gy * 4 + gx)
    coverage = np.bincount(cells // 16, minlength=N) / 16.0
    return dense & (coverage >= options.dense_min_coverage)


def _shared_counts(obs_view, obs_point, P: int, N: int, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(M,) float64 sparse points shared by the view pairs (r[m], c[m]) (repeats count once)."""
    A = _incidence(obs_view, obs_point, N, P)
    return np.asarray(A[r].multiply(A[c]).sum(axis=1), dtype=np.float64).ravel()


def _passes_baseline(cam_T_world, depth, r, c, options) -> tuple[np.ndarray, np.ndarray]:
    """(ok (M,) bool, theta (M,) degrees): pairs whose axis-point triangulation angle lies in
    [min_triangulation_angle_deg, sequence_max_angle_deg] and whose axes differ by at most
    sequence_max_axis_angle_deg."""
    theta, axis_cos = _pair_geometry(cam_T_world, depth, r, c)
    ok = (theta >= options.min_triangulation_angle_deg) & (theta <= options.sequence_max_angle_deg)
    ok &= axis_cos >= np.cos(np.radians(options.sequence_max_axis_angle_deg)) - 1e-12
    return ok & (r != c), theta


def sequence_sources(
    cam_T_world: np.ndarray,
    depth_ranges: np.ndarray,
    order: np.ndarray,
    S: int,
    *,
    points3d: np.ndarray | None = None,
    obs_view: np.ndarray | None = None,
    obs_point: np.ndarray | None = None,
    K: np.ndarray | None = None,
    sizes: np.ndarray | None = None,
    options: ViewSelectionOptions = DEFAULT_OPTIONS,
):
    """(pairs (N,S) int64 -1 padded, scores (N,S) float64) for an ordered capture (video).

    cam_T_world: (N, 4, 4); depth_ranges: (N, 2) scene units (their mean is the depth of the
    baseline check); order: (N,) frame numbers or timestamps (capture order); points3d: (P, 3)
    world or None; obs_view, obs_point: (O,) int64 observations; K: (N, 3, 3) at the
    resolution of sizes (N, 2) (H, W), or None (then the spread of the points is not checked).

    A view with dense, well spread sparse points (`_dense_views`) keeps its `covisible_sources`
    (score = shared points). The others, and dense views left without a source, take among
    the views within `sequence_window` places of them in capture order the ones that pass
    the baseline check (`_passes_baseline`: axis-point triangulation angle in
    [min_triangulation_angle_deg, sequence_max_angle_deg], optical axes within
    sequence_max_axis_angle_deg), most shared points first, then the angle closest to
    sequence_target_angle_deg (score = shared points + a Gaussian of the angle in (0, 1)),
    then nearer in time. Slots the window leaves empty (a wide-baseline capture: a ring of
    few photos, a strided video) take the view's next covisible sources (score = shared
    points, capped at half the slot before's).
    """
    N = cam_T_world.shape[0]
    depth = depth_ranges.mean(axis=1)
    pairs = np.full((N, S), -1, dtype=np.int64)
    scores = np.zeros((N, S))
    have_points = points3d is not None and obs_view is not None and obs_view.size > 0
    dense = (_dense_views(cam_T_world, K, sizes, points3d, obs_view, obs_point, options)
             if have_points else np.zeros(N, bool))
    covis = None
    if have_points:
        centers = np.stack([camera_center(T) for T in cam_T_world])
        covis = covisible_sources(obs_view, obs_point, points3d, centers, S, options)
    if dense.any():  # today's covisibility rule where the points can carry it
        pairs[dense], scores[dense] = covis[0][dense], covis[1][dense]
    rest = np.flatnonzero(pairs[:, 0] < 0)
    if rest.size:
        rank = np.empty(N, np.int64)
        by_time = np.argsort(order, kind="stable")
        rank[by_time] = np.arange(N)
        W = options.sequence_window
        offsets = np.r_[np.arange(-W, 0), np.arange(1, W + 1)]
        cand_rank = rank[rest, None] + offsets[None, :]  # R x 2W
        inside = (cand_rank >= 0) & (cand_rank < N)
        r = np.broadcast_to(rest[:, None], cand_rank.shape)[inside]
        c = by_time[cand_rank[inside]]
        ok, theta = _passes_baseline(cam_T_world, depth, r, c, options)
        prior = options.sequence_target_angle_deg
        sigma = np.where(theta < prior, options.prior_sigma_below_deg, options.prior_sigma_above_deg)
        gap = np.abs(cand_rank - rank[rest, None])[inside]
        score = np.exp(-((theta - prior) ** 2) / (2 * sigma**2)) * 0.999 + 1e-3 / (1 + gap)  # ties: nearer in time
        if have_points:  # shared points first, the angle prior (< 1) orders the rest
            score = score + _shared_counts(obs_view, obs_point, points3d.shape[0], N, r, c)
        p2, s2 = _top_per_row(r[ok], c[ok], score[ok], N, S)
        pairs[rest], scores[rest] = p2[rest], s2[rest]
        if covis is not None:  # slots the window leaves empty: covisible views, best first
            _fill_free_slots(pairs, scores, covis[0], covis[1], rest)
    return pairs, scores


def _fill_free_slots(pairs, scores, extra, extra_scores, rows) -> None:
    """In place: the -1 slots of pairs[rows] (N, S) take, in order, the entries of extra[rows]
    (N, S) not already in the row; score: their extra_scores capped at half the slot before's
    (scores stay best first)."""
    S = pairs.shape[1]
    for v in rows:
        free = int((pairs[v] < 0).sum())
        if free == 0:
            continue
        have = S - free
        new = [(j, sc) for j, sc in zip(extra[v], extra_scores[v]) if j >= 0 and j not in pairs[v, :have]]
        for k, (j, sc) in enumerate(new[:free]):
            prev = scores[v, have + k - 1] if have + k else np.inf
            pairs[v, have + k], scores[v, have + k] = j, min(sc, prev / 2)


def select_source_views(
    cam_T_world: np.ndarray,
    depth_ranges: np.ndarray,
    num_sources: int,
    *,
    points3d: np.ndarray | None = None,
    obs_view: np.ndarray | None = None,
    obs_point: np.ndarray | None = None,
    listed_pairs: list[list[tuple[int, float]]] | None = None,
    order: np.ndarray | None = None,
    mode: SelectionMode = "covisibility",
    K: np.ndarray | None = None,
    sizes: np.ndarray | None = None,
    options: ViewSelectionOptions = DEFAULT_OPTIONS,
):
    """(pairs (N,S) int64 -1 padded, pair_scores (N,S) float64) best first, S = num_sources.

    cam_T_world: (N, 4, 4); depth_ranges: (N, 2) scene units (used by the fallback);
    points3d: (P, 3) world or None; obs_view, obs_point: (O,) int64 observations;
    listed_pairs: per view (source, score) pairs of an MVSNet pair.txt, used as given (zero
    scores only when a view has no positive one) instead of the rules below.
    order: (N,) capture order (frame numbers, `capture_order`) or None; mode: "sequence"
    (`sequence_sources`; needs order), "covisibility", or "auto" (sequence when order is
    given and the model has sparse points); K (N, 3, 3), sizes (N, 2) (H, W): intrinsics for the sequence rule's spread check.
    Covisibility: `covisible_sources` with sparse points. Views left with no source (or a
    model with no points) fall back to `geometric_scores`.
    """
    N = cam_T_world.shape[0]
    S = num_sources
    if listed_pairs is not None:
        pairs = np.full((N, S), -1, dtype=np.int64)
        scores = np.zeros((N, S))
        for v, lst in enumerate(listed_pairs):
            lst = [(j, s) for j, s in lst if s > 0] or lst
            lst = sorted(lst, key=lambda t: -t[1])[:S]
            for k, (j, s) in enumerate(lst):
                pairs[v, k] = j
                scores[v, k] = s
        return pairs, scores
    if mode == "sequence" and order is None:
        raise ValueError("view selection 'sequence' needs the capture order of the views")
    centers = np.stack([camera_center(T) for T in cam_T_world])
    has_points = points3d is not None and obs_view is not None and obs_view.size > 0
    if order is not None and (mode == "sequence" or (mode == "auto" and has_points)):
        pairs, scores = sequence_sources(cam_T_world, depth_ranges, order, S, points3d=points3d,
                                         obs_view=obs_view, obs_point=obs_point, K=K, sizes=sizes,
                                         options=options)
    elif has_points:
        pairs, scores = covisible_sources(obs_view, obs_point, points3d, centers, S, options)
    else:
        pairs, scores = _top_per_row(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), N, S)
    lonely = np.flatnonzero(pairs[:, 0] < 0)
    step = max(1, min(1024, _GEOMETRIC_BLOCK // N))  # bounded memory: step x N scores at a time
    for c0 in range(0, lonely.size, step):
        rows = lonely[c0 : c0 + step]
        geo = geometric_scores(cam_T_world, depth_ranges, rows, options)
        rr = np.repeat(rows, N)
        cc = np.tile(np.arange(N), rows.size)
        p2, s2 = _top_per_row(rr, cc, geo.ravel(), N, S)
        pairs[rows], scores[rows] = p2[rows], s2[rows]
    return pairs, scores


def sparse_depth_ranges(
    cam_T_world: np.ndarray,
    K: np.ndarray,
    sizes: np.ndarray,
    points3d: np.ndarray,
    obs_view: np.ndarray,
    obs_point: np.ndarray,
    options: ViewSelectionOptions = DEFAULT_OPTIONS,
) -> np.ndarray:
    """(N, 2) per-view depth range, scene units, reference camera: the `depth_percentiles`
    (1st, 99th) of the depths of the sparse points the view observes, times `depth_widen`
    (0.75, 1.25). Views observing fewer than `min_points_for_range` points in front use every
    sparse point that projects into their image; rows stay NaN for views with none.

    cam_T_world: (N, 4, 4); K: (N, 3, 3) at the resolution of `sizes` (N, 2) (H, W);
    points3d: (P, 3) world; obs_view, obs_point: (O,) int64 observations.
    """
    N = cam_T_world.shape[0]
    out = np.full((N, 2), np.nan)
    pts = points3d
    order = np.argsort(obs_view, kind="stable")
    ov, op = obs_view[order], obs_point[order]
    bounds = np.searchsorted(ov, np.arange(N + 1))
    lo_f, hi_f = options.depth_widen
    for v in range(N):
        T = cam_T_world[v]
        d = np.zeros(0)
        sel = op[bounds[v] : bounds[v + 1]]
        if sel.size:
            d = pts[sel] @ T[2, :3] + T[2, 3]
            d = d[d > 0]
        if d.size < options.min_points_for_range:
            # Fallback: every sparse point in front of the camera that projects into the image.
            Xc = pts @ T[:3, :3].T + T[:3, 3]
            z = Xc[:, 2]
            ok = z > 0
            uv = Xc[ok] @ K[v].T
            uv = uv[:, :2] / uv[:, 2:3]
            h, w = sizes[v]
            inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)
            d = z[ok][inside]
        if d.size < 1:
            continue
        lo, hi = np.percentile(d, list(options.depth_percentiles))
        out[v] = (lo * lo_f, hi * hi_f)
    return out


def clamp_depth_ranges(r: np.ndarray, options: ViewSelectionOptions = DEFAULT_OPTIONS) -> np.ndarray:
    """(N, 2) ranges guarded against degenerate ones: min > 0, min >= max x
    `min_depth_fraction` (max/min at most 1000 by default), never min >= max."""
    r = r.copy()
    hi = r[:, 1]
    lo = np.maximum(r[:, 0], hi * options.min_depth_fraction)
    hi = np.where(hi <= lo, lo * 1.01 + 1e-9, hi)
    r[:, 0], r[:, 1] = lo, hi
    return r
