"""Partitions of a job: which views each partition owns, which fused parts it owns, and which
partitions a job reconstructs (the maps these need are worked out by `plan.py`).

Wires `pipeline.partition` to the job spec (`partition.max_views`, `overlap_rings`, `only`).
Everything here is a function of the cameras, pairs and spec, so the driver, the DAG and a
later run over the same store agree on part numbers. Computes nothing itself.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import numpy as np

from patchflow.pipeline.partition import Partition, partition_views
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.spec import JobSpec

__all__ = ["FUSION_GROUP_SIZE", "scene_partitions", "fusion_layout", "selected_partitions"]

FUSION_GROUP_SIZE = 4
"""Reference views fused per fusion task (fixed, so a restarted job finds the same parts)."""

def scene_partitions(spec: JobSpec, meta) -> list[Partition]:
    """Partitions of all views of the scene: one holding every view when partition.max_views
    is 0 (the default), else bounded-size clusters with overlap (pipeline.partition)."""
    p = spec.partition
    n = meta.num_views
    if p.max_views <= 0 or n <= p.max_views:
        return [Partition(0, tuple(range(n)), ())]
    return _cached(meta.cam_T_world.tobytes(), meta.pairs.tobytes(), meta.cam_T_world.shape,
                   meta.pairs.shape, int(p.max_views), int(p.overlap_rings))


@lru_cache(maxsize=8)
def _cached(T: bytes, P: bytes, tshape, pshape, max_views: int, rings: int) -> list[Partition]:
    cam = np.frombuffer(T, dtype=np.float64).reshape(tshape)
    pairs = np.frombuffer(P, dtype=np.int64).reshape(pshape)
    return partition_views(cam, pairs, max_views, rings)


def selected_partitions(spec: JobSpec, parts: list[Partition]) -> list[int]:
    """Indices of the partitions this job reconstructs (partition.only, default all)."""
    only = spec.partition.only
    if only is None:
        return [p.index for p in parts]
    bad = [i for i in only if i >= len(parts)]
    if bad:
        raise PatchflowInputError(
            f"partition.only names partition {bad[0]} but the scene has {len(parts)} "
            f"partition(s) of at most {spec.partition.max_views} views (0..{len(parts) - 1})",
            field="partition.only")
    return sorted(set(int(i) for i in only))


def fusion_layout(spec: JobSpec, meta, refs: list[int],
                  partitions: Sequence[Partition] | None = None) -> tuple[list[list[int]], list[int]]:
    """(groups, part_of_partition): fused parts over the whole job, partition by partition;
    groups[p] = the reference views of part p (FUSION_GROUP_SIZE at a time, all from one
    partition's core); part_of_partition[p] = that partition. A reference view is in exactly
    one part: the border rule (pipeline.partition). partitions: `scene_partitions(spec, meta)`
    when the caller has them already."""
    refset = set(int(v) for v in refs)
    groups: list[list[int]] = []
    owner: list[int] = []
    for part in (scene_partitions(spec, meta) if partitions is None else partitions):
        core = [v for v in part.core if v in refset]
        for i in range(0, len(core), FUSION_GROUP_SIZE):
            groups.append(core[i:i + FUSION_GROUP_SIZE])
            owner.append(part.index)
    return groups, owner
