"""The records a scene passes through: `RawScene` (what a format reader hands over, at the
files' resolution) and `LoadedScene` (what `read_scene` returns, at working resolution).

Data only: no file access, no checks.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from patchflow.pipeline.types import SceneMeta
from patchflow.service.job.spec import ColmapSource, MvsnetSource

__all__ = ["LoadedScene", "RawScene"]


@dataclass
class LoadedScene:
    """A read and validated scene.

    meta: cameras and view graph at working resolution.
    image_paths: N image files on disk (same order as meta.names).
    source: the spec's scene source.
    distortion: per view None (pinhole) or (K_orig (3,3) (0,0)-convention at the file's
        resolution, cv2 distortion coefficients): images are undistorted to K_orig, then resized.
    depth_origin: where meta.depth_ranges came from (job spec, cam files and how their depth
        lines were read, sparse points) and how many minima the degenerate-range guard raised.
    """

    meta: SceneMeta
    image_paths: list[Path]
    source: ColmapSource | MvsnetSource
    distortion: list[tuple[np.ndarray, np.ndarray] | None] = field(default_factory=list)
    depth_origin: str = ""  # where meta.depth_ranges came from and how they were guarded



@dataclass
class RawScene:
    """One format reader's result (COLMAP or MVSNet), cameras at the files' resolution.

    names: N image names (sorted); image_paths: their files.
    K: (N, 3, 3) intrinsics, (0, 0) pixel-centre convention; cam_T_world: (N, 4, 4).
    original_sizes: (N, 2) int (H, W) of the image files; distortion: per view None or
        (K_orig (3, 3), cv2 distortion coefficients).
    points3d: (P, 3) world sparse points or None; obs_view / obs_point: (O,) int64 view and
        point index of each observation (empty without points).
    depth_ranges: (N, 2) from the source files (MVSNet cam files) or None; depth_origin: how
        they were read (e.g. "the cam files' depth lines, read as 'depth_min depth_max' ...").
    pairs: per view (source view, score) pairs of an MVSNet pair.txt or None; pair_file: that
        file; pair_lines: view -> line number of its source line there.
    """

    names: list[str]
    names: list[str]
    image_paths: list[Path]
    K: np.ndarray  # (N,3,3) at file resolution
    cam_T_world: np.ndarray  # (N,4,4)
    original_sizes: np.ndarray  # (N,2) (H,W)
    distortion: list
    points3d: np.ndarray | None  # (P,3)
    obs_view: np.ndarray  # (O,) view index of each observation
    obs_point: np.ndarray  # (O,) point index of each observation
    depth_ranges: np.ndarray | None = None  # (N,2) from the source files (MVSNet)
    pairs: list[list[tuple[int, float]]] | None = None  # from pair.txt (MVSNet)
    pair_file: Path | None = None  # the pair.txt read (MVSNet)
    pair_lines: dict[int, int] = field(default_factory=dict)  # view -> line of its sources in pair.txt
    depth_origin: str | None = None  # where depth_ranges came from, for messages

