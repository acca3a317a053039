"""Plain tensor containers passed between patchflow steps.

Owns the problem/result types of the PatchMatch stage functions. No I/O, no Ray: the service
fills these from the store, calls `pipeline`, and writes the results back.

Conventions used everywhere in patchflow:
- pixel (u, v) = (column, row); the centre of the top-left pixel is (0, 0) (COLMAP's is
  (0.5, 0.5): readers subtract 0.5 from its cx, cy);
- `cam_T_world` (4, 4) maps world points to camera points, x_cam = R x_world + t, camera looks
  along +z, y down;
- depth is the camera-space z, in scene units; normals are unit vectors in the reference
  camera frame, oriented towards the camera (n . ray < 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class ViewTensors:
    """One view at one stage's resolution.

    image: (3, H, W) float32 RGB in [0, 1].
    K: (3, 3) float32 intrinsics at this resolution, (0, 0) pixel-centre convention.
    cam_T_world: (4, 4) float32 world-to-camera.
    features: (C, H, W) float32 learned features at this resolution, or None (ncc scorer).
    coplanarity: (9, H, W) float32 supporting-pixel weights (row-major 3x3, centre at 4), or None.
    mask: (H, W) bool pixels to reconstruct / that may support a match (True), or None = all
        (see pipeline/masking.py and pipeline/source_masks.py).
    """

    image: torch.Tensor
    K: torch.Tensor
    cam_T_world: torch.Tensor
    features: torch.Tensor | None = None
    coplanarity: torch.Tensor | None = None
    mask: torch.Tensor | None = None

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.image.shape[-2]), int(self.image.shape[-1])


@dataclass
class StageMaps:
    """Output of one stage for one reference view, at that stage's resolution.

    depth: (H, W) float32, scene units, reference camera z; 0 where invalid.
    normal: (3, H, W) float32 unit normals, reference camera frame, facing the camera.
    visibility: (S, H, W) float32 per-source visibility weights in [0, 1] (S = number of sources).
    score: (H, W) float32 final selection score (lower is better).
    """

    depth: torch.Tensor
    normal: torch.Tensor
    visibility: torch.Tensor
    score: torch.Tensor


@dataclass
class StageProblem:
    """Everything `run_stage` needs for one reference view at one stage.

    stage: index into PatchMatchOptions.scales.
    ref / sources: views at this stage's resolution (sources in the order of the view pairs).
    depth_range: (min, max) reference-camera depth, scene units.
    prev_ref: this view's maps of stage-1 (any resolution; upsampled by nearest), None at stage 0.
    prev_sources: the sources' maps of stage-1 (same order as `sources`) for geometric
        consistency, None at stage 0 or when it is off; an entry may be None (missing).
    """

    stage: int
    ref: ViewTensors
    sources: list[ViewTensors]
    depth_range: tuple[float, float]
    prev_ref: StageMaps | None = None
    prev_sources: list[StageMaps | None] | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class SceneMeta:
    """Cameras and view graph of one scene at the working resolution (what the store keeps).

    names: N image file names, relative to the scene's image folder, unique.
    K: (N, 3, 3) float64 working-resolution intrinsics, (0, 0) pixel-centre convention.
    cam_T_world: (N, 4, 4) float64 world-to-camera.
    sizes: (N, 2) int64 working image (H, W).
    original_sizes: (N, 2) int64 (H, W) of the files on disk.
    depth_ranges: (N, 2) float64 (min, max) reference-camera depth, scene units.
    pairs: (N, S) int64 source view indices per view, best first, -1 padded.
    pair_scores: (N, S) float64 view-selection scores of `pairs` (0 where padded).
    ref_views: indices of the views to reconstruct (all views when the spec names none).
    points3d: (P, 3) float64 sparse world points, or None.
    """

    names: list[str]
    K: "np.ndarray"
    cam_T_world: "np.ndarray"
    sizes: "np.ndarray"
    original_sizes: "np.ndarray"
    depth_ranges: "np.ndarray"
    pairs: "np.ndarray"
    pair_scores: "np.ndarray"
    ref_views: list[int]
    points3d: "np.ndarray | None" = None

    @property
    def num_views(self) -> int:
        return len(self.names)

    def sources(self, view: int) -> list[int]:
        """Source view indices of `view`, best first."""
        return [int(j) for j in self.pairs[view] if j >= 0]
