"""Frozen option models of the algorithm steps (PatchMatch, fusion, masks).

Owns every tunable number of `pipeline/`, with units in field names and bounds. The job spec
(`service/spec.py`) embeds these models; nothing here reads files or knows about Ray.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class FrozenModel(BaseModel):
    """Base of every options model and of the job spec (pipeline/ and service/): unknown
    fields are an error and instances are immutable (resolve into a copy with model_copy)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class PatchMatchOptions(FrozenModel):
    """Coarse-to-fine PatchMatch inference (paper Sec. 3)."""

    scales: tuple[float, ...] = Field(
        (0.125, 0.25, 0.5, 1.0),
        description="Resolution of each stage as a fraction of the working image, coarse to fine "
        "(paper: 1/8, 1/4, 1/2; the default adds a last stage at the working resolution, so the "
        "maps have the working size).",
    )
    iterations_per_scale: tuple[int, ...] = Field(
        (8, 3, 1, 1),
        description="PatchMatch iterations run at each stage (paper inference: 8, 3, 3; default "
        "8, 3, 1, 1).",
    )
    scorer: Literal["learned", "ncc"] = Field(
        "ncc",
        description="Photometric scorer: 'learned' (coplanarity-weighted group-wise correlation + "
        "MLP log-disbelief) or 'ncc' (bilaterally weighted NCC on intensities, no learned parts).",
    )
    num_selected_views: int = Field(
        3, ge=1, le=16, description="Source views kept per pixel by pixelwise view selection (top-k)."
    )
    geometric_consistency: bool = Field(
        True, description="Add the forward-backward reprojection term of paper Eq. 5 at stages > 0."
    )
    geometric_max_px: float = Field(
        3.0, gt=0, le=100, description="G_max: cap of the reprojection error term, pixels."
    )
    geometric_weight: float | None = Field(
        None,
        ge=0,
        le=10,
        description="Weight of the capped reprojection error against the photometric score; unset "
        "resolves per scorer (learned: 1.0 as in the paper, ncc: 0.2 as in ACMM).",
    )
    geometric_sampling: Literal["nearest", "bilinear"] = Field(
        "nearest",
        description="How the source view's previous-stage depth is sampled for the reprojection "
        "error (nearest keeps depth edges; bilinear is smoother on slanted surfaces).",
    )
    adaptive_sampling_k: int = Field(
        8,
        ge=1,
        le=8,
        description="Supporting pixels used of the 8 non-centre ones, drawn from the coplanarity "
        "distribution (3 or 5 trade quality for speed; 8 uses all).",
    )
    support_dilation_px: int = Field(
        3, ge=1, le=8, description="Dilation of the 3x3 supporting-pixel pattern, pixels."
    )
    depth_perturbation: float = Field(
        0.25,
        gt=0,
        le=1,
        description="Initial random depth perturbation as a fraction of the view's inverse-depth "
        "range; halves every iteration.",
    )
    normal_perturbation_deg: float = Field(
        30.0, gt=0, le=90, description="Initial random normal perturbation, degrees; halves per iteration."
    )
    perturbation_decay: float = Field(
        0.5, gt=0, le=1, description="Factor applied to both perturbations after each iteration."
    )
    perturbation_stage_decay: float = Field(
        1.0,
        gt=0,
        le=1,
        description="Factor applied to the initial perturbations once per stage (stage s starts at "
        "depth_perturbation * factor^s), so finer stages refine instead of re-exploring.",
    )
    score_max: float = Field(
        4.0, gt=0, le=100, description="S_max: upper end of the photometric log-disbelief range."
    )
    ncc_sigma_color: float = Field(
        0.2, gt=0, le=10, description="Bilateral colour sigma of the ncc scorer (intensity in [0, 1])."
    )
    ncc_sigma_spatial_px: float = Field(
        3.0, gt=0, le=50, description="Bilateral spatial sigma of the ncc scorer, pixels."
    )
    ncc_window_radius: int = Field(
        2,
        ge=1,
        le=7,
        description="ncc scorer: half-size of the square window of supporting samples; 1 is the 3x3 "
        "pattern with support_dilation_px spacing, r > 1 a (2r+1)^2 window with ncc_window_step_px "
        "spacing (denser, slower). Default 2 (5x5, step 2): on hololens_000_dev +3.3 points within "
        "5 cm over the 3x3 pattern (benchmarks/depth_quality.py). Adaptive sampling keeps the same "
        "fraction (adaptive_sampling_k / 8) of a denser window's non-centre samples.",
    )
    ncc_window_step_px: int = Field(
        2, ge=1, le=8, description="ncc scorer: spacing of the window samples when ncc_window_radius > 1, pixels."
    )
    last_stage_window: Literal["full", "checker"] = Field(
        "checker",
        description="ncc scorer with ncc_window_radius > 1: the window samples of the stages at the "
        "last stage's resolution (not the first stage): 'full' (all (2r+1)^2) or 'checker' (those "
        "whose window coordinates sum to an even number: 13 of 25, the same footprint; about 40 % "
        "less scoring at the most expensive stage). Coarser stages keep the full window.",
    )
    propagation: Literal["fixed", "checkerboard"] = Field(
        "checkerboard",
        description="Candidate propagation: 'fixed' (PatchMatch-RL: the neighbours at +-1, 3, 5 on "
        "the row and column) or 'checkerboard' (ACMH-style adaptive sampling: of the other "
        "checkerboard colour, the lowest-cost plane of each of 8 regions, 4 near V-shaped ones "
        "and 4 far strips up to 23 px away).",
    )
    refinement: Literal["paired", "separate"] = Field(
        "separate",
        description="Random refinement candidates: 'paired' (perturbed depth / normal / both, one "
        "random plane) or 'separate' (ACMH-style: also a random depth with the current normal "
        "and the current depth with a random normal).",
    )
    last_stage_search: Literal["full", "local"] = Field(
        "local",
        description="Candidates of the last stage (when there is more than one) and of any stage "
        "before it at the same scale: 'full' (the same as every stage) or 'local' (a refinement of "
        "the upsampled planes: only the nearest "
        "neighbours propagate, the 4 near checkerboard regions or the +-1 row/column neighbours, "
        "and only the perturbations of the current plane are tried, no random planes; 8 "
        "candidates instead of 15-17, about half the cost of a full-resolution last stage).",
    )
    view_selection: Literal["current", "joint"] = Field(
        "joint",
        description="Pixelwise view selection of the ncc scorer: 'current' (the k sources that match "
        "the current plane best) or 'joint' (default; ACMH multi-hypothesis: a source's weight comes "
        "from its costs over the current and all propagated planes, counting good and bad matches, "
        "with the previous iteration's selected sources as a prior). The learned scorer ignores it: "
        "it always selects with its view network.",
    )
    upsampling: Literal["nearest", "bilateral"] = Field(
        "bilateral",
        description="How a stage starts from the previous stage's planes: 'nearest' (paper: "
        "nearest-neighbour copy of depth and normal) or 'bilateral' (joint bilateral selection: "
        "of the 3x3 coarse planes around a pixel, the one whose coarse pixel is closest in "
        "position and intensity, re-intersected with the pixel's own ray).",
    )
    planar_prior: bool = Field(
        False,
        description="ACMP-style planar prior at stages > 0: the confident pixels of the previous "
        "stage (lowest score per 4x4 cell, below 0.15 S_max) are triangulated (Delaunay), each "
        "triangle's plane is a prior for the pixels it covers; its plane joins the candidates and "
        "a bounded penalty for leaving it joins the candidate score (helps low texture).",
    )
    planar_prior_weight: float = Field(
        0.3,
        ge=0,
        le=10,
        description="Largest penalty of the planar prior, in units of the ncc cost 1 - NCC in [0, 2] "
        "(scaled like the photometric score; learned: log-disbelief units).",
    )
    fused_kernel: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Use the fused supporting-pixel correlation kernel (C++/OpenMP on CPU, Triton on "
        "CUDA) instead of plain PyTorch; 'auto' uses it where it builds (a warning when it cannot), "
        "'on' fails when it cannot.",
    )
    seed: int = Field(0, ge=0, description="Seed of the random initialisation and perturbations.")

    @model_validator(mode="after")
    def _check(self) -> "PatchMatchOptions":
        if len(self.scales) != len(self.iterations_per_scale):
            hint = ""
            if "scales" not in self.model_fields_set:
                hint = (f" (scales is left at its default {tuple(self.scales)}, which ends with a stage at "
                        f"the working resolution; set scales as well, e.g. the paper's [0.125, 0.25, 0.5] "
                        f"for three entries)")
            raise ValueError(
                f"scales has {len(self.scales)} entries but iterations_per_scale has "
                f"{len(self.iterations_per_scale)}{hint}"
            )
        if not self.scales:
            raise ValueError("scales must name at least one stage")
        for s in self.scales:
            if not (0 < s <= 1):
                raise ValueError(f"scales entries must be in (0, 1], got {s}")
        if list(self.scales) != sorted(self.scales):
            raise ValueError("scales must increase from coarse to fine")
        for n in self.iterations_per_scale:
            if not (1 <= n <= 64):
                raise ValueError(f"iterations_per_scale entries must be in [1, 64], got {n}")
        return self

    def resolved_geometric_weight(self) -> float:
        if self.geometric_weight is not None:
            return self.geometric_weight
        return 1.0 if self.scorer == "learned" else 0.2


class FusionOptions(FrozenModel):
    """Consistency fusion of per-view depth/normal maps into one point cloud."""

    max_reprojection_px: float = Field(
        2.0, gt=0, le=50, description="Reprojection error below which a source view agrees, pixels."
    )
    max_relative_depth: float = Field(
        0.01, gt=0, le=1, description="Relative depth difference below which a source view agrees."
    )
    max_normal_deg: float = Field(
        10.0, gt=0, le=180, description="Normal angle below which a source view agrees, degrees."
    )
    min_consistent_views: int = Field(
        2, ge=1, le=32, description="Agreeing source views needed to keep a pixel (geometric mask)."
    )
    max_fusion_views: int = Field(
        10,
        ge=1,
        le=64,
        description="Views each reference is checked against: its source views with maps first, "
        "then the other views with maps (at any stage, e.g. sources computed only for geometric "
        "consistency) whose frusta overlap it most.",
    )
    min_view_overlap: float = Field(
        0.2,
        ge=0,
        le=1,
        description="Fraction of a reference's frustum samples another view must see to be fused "
        "against it (its own source views always are).",
    )
    min_cost_confidence: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Photometric mask: keep pixels whose cost confidence 1 - cost / score_max is at "
        "least this (0 = off). The confidence is stored and exported either way.",
    )
    upsample_median: bool = Field(
        True,
        description="Upsample maps to the working image by nearest neighbour, then 5x5 median "
        "(paper: +3.3 F1 at 2 cm).",
    )
    median_kernel_px: int = Field(5, ge=1, le=15, description="Median filter size, pixels (odd).")
    rows_per_chunk: int = Field(
        128, ge=8, le=4096, description="Rows of the reference image processed at once (memory bound)."
    )

    @model_validator(mode="after")
    def _odd(self) -> "FusionOptions":
        if self.median_kernel_px % 2 == 0:
            raise ValueError("median_kernel_px must be odd")
        return self


class MaskOptions(FrozenModel):
    """Per-image masks: pixels at or below `threshold` are never reconstructed."""

    path: str = Field(
        ..., min_length=1,
        description="Mask folder; the mask of image `a/b.jpg` is `a/b.jpg.png` (COLMAP's convention) "
        "or `a/b.png`. Single-channel or RGB PNG at the image's size; relative paths resolve "
        "against the spec file's folder.",
    )
    missing_masks: Literal["error", "unmasked"] = Field(
        "error",
        description="An image without a mask file: 'error' (the job is refused, naming the image) or "
        "'unmasked' (that image is reconstructed everywhere).",
    )
    threshold: int = Field(
        0, ge=0, le=254,
        description="Mask values <= threshold are ignored (0: COLMAP's convention, only 0 is ignored; "
        "127 for anti-aliased masks like DTU's).",
    )

    @field_validator("path")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("path must not be empty")
        return v
