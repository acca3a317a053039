"""Scene partitioning: bounded-size clusters of views with overlap, the unit of fusion and
scheduling for large scenes (the role of CMVS clusters in COLMAP and of sub-scenes in OpenMVS).

Owns the clustering math only (numpy; never opens files). Views are split by recursive
bisection at the median of their principal axis in a space of camera centres and viewing
directions (directions weighted by the spread of the centres, so cameras at one place looking
different ways still separate), until every cluster's core has at most `max_views` views.
Each partition then adds, as overlap, the source views its core views read (the pair graph,
built from sparse covisibility when the scene has points) up to `overlap_rings` rings.

Border rule: every view is in exactly one core. A partition fuses (emits points for) its core
views only; overlap views are reconstructed or read for geometric consistency and as fusion
sources but emit nothing there, so a fused point is claimed by exactly one partition and the
union over partitions is the cloud of the unpartitioned job.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Partition", "partition_views", "camera_centres", "viewing_directions"]


@dataclass(frozen=True)
class Partition:
    """One cluster: `core` (views it owns and fuses), `overlap` (extra views it reads)."""

    index: int
    core: tuple[int, ...]
    overlap: tuple[int, ...]

    @property
    def views(self) -> tuple[int, ...]:
        """Core and overlap views, ascending."""
        return tuple(sorted(set(self.core) | set(self.overlap)))


def camera_centres(cam_T_world: np.ndarray) -> np.ndarray:
    """(N, 3) float64 world camera centres of world-to-camera transforms (N, 4, 4)."""
    T = np.asarray(cam_T_world, dtype=np.float64)
    R, t = T[:, :3, :3], T[:, :3, 3]
    return -np.einsum("nji,nj->ni", R, t)  # -R^T t


def viewing_directions(cam_T_world: np.ndarray) -> np.ndarray:
    """(N, 3) float64 unit optical axes (camera +z) in the world frame."""
    T = np.asarray(cam_T_world, dtype=np.float64)
    return T[:, 2, :3] / np.linalg.norm(T[:, 2, :3], axis=1, keepdims=True)


def _bisect(ids: np.ndarray, X: np.ndarray, max_views: int, out: list[np.ndarray]) -> None:
    if len(ids) <= max_views:
        out.append(np.sort(ids))
        return
    Y = X[ids] - X[ids].mean(axis=0)
    # principal axis (largest singular vector); sign fixed so results are deterministic
    _, _, vt = np.linalg.svd(Y, full_matrices=False)
    axis = vt[0] * (1.0 if vt[0][np.argmax(np.abs(vt[0]))] >= 0 else -1.0)
    proj = Y @ axis
    order = np.lexsort((ids, proj))  # ties broken by view index
    # k clusters are needed at least: two halves of k/2 clusters' worth each, the left one
    # full (fewer, fuller clusters); two clusters split in the middle
    k = -(-len(ids) // max_views)
    left_n = len(ids) // 2 if k == 2 else -(-k // 2) * max_views
    _bisect(ids[order[:left_n]], X, max_views, out)
    _bisect(ids[order[left_n:]], X, max_views, out)


def partition_views(cam_T_world: np.ndarray, pairs: np.ndarray, max_views: int,
                    overlap_rings: int = 1, views: list[int] | None = None) -> list[Partition]:
    """Bounded-size partitions of `views` (default all) with overlap.

    cam_T_world: (N, 4, 4) world-to-camera; pairs: (N, S) int source views, -1 padded.
    max_views: most core views per partition (>= 1); overlap_rings: rings of source views added
    as overlap (0: none). Returns partitions ordered along the first split axis, cores
    disjoint and covering `views`. Deterministic.
    """
    if max_views < 1:
        raise ValueError(f"max_views must be >= 1, got {max_views}")
    if overlap_rings < 0:
        raise ValueError(f"overlap_rings must be >= 0, got {overlap_rings}")
    T = np.asarray(cam_T_world, dtype=np.float64)
    P = np.asarray(pairs)
    n = len(T)
    if T.shape[1:] != (4, 4) or P.ndim != 2 or len(P) != n:
        raise ValueError(f"expected cam_T_world (N, 4, 4) and pairs (N, S), got {T.shape}, {P.shape}")
    ids = np.arange(n) if views is None else np.unique(np.asarray(views, dtype=np.int64))
    if len(ids) == 0:
        return []
    c = camera_centres(T)
    d = viewing_directions(T)
    spread = float(np.sqrt(((c[ids] - c[ids].mean(axis=0)) ** 2).sum(axis=1).mean())) or 1.0
    X = np.concatenate([c, 0.5 * spread * d], axis=1)
    cores: list[np.ndarray] = []
    _bisect(ids, X, int(max_views), cores)
    out = []
    for i, core in enumerate(cores):
        have = set(int(v) for v in core)
        ring = set(have)
        extra: set[int] = set()
        for _ in range(overlap_rings):
            nxt = {int(j) for v in ring for j in P[v] if j >= 0} - have - extra
            extra |= nxt
            ring = nxt
        out.append(Partition(i, tuple(int(v) for v in core), tuple(sorted(extra))))
    return out
