"""Coarse-to-fine PatchMatch inference (paper Sec. 3), the stage driver: one iteration, one
stage, all stages.

Owns candidate scoring (photometric and geometric through the stage's `pipeline.scorers`, paper
Eq. 5), candidate selection (argmin at inference, sampled with log-probabilities for REINFORCE
training), `patchmatch_iteration`, `run_stage` (one stage of one reference view, with its seed
`stage_seed`) and `reconstruct_views` (all stages in memory). The parts it drives live by
concept: `pipeline.context` (views at a stage scale, StageContext), `pipeline.search_space`
(which candidates, how many), `pipeline.plane_init` (random and upsampled planes),
`pipeline.candidates` (propagation and perturbation), `pipeline.view_selection` (pixelwise view
selection), `pipeline.planar_prior` (ACMP prior), `pipeline.source_masks` (masks inside the
engine). Masked stages (`pipeline.masking.run_stage_masked`) run on top of this module. Their
public names are re-exported here, so `from patchflow.pipeline.patchmatch import X` keeps working.
Pure tensor functions; no file or store access (the service reads/writes the maps).

A plane per reference pixel is (depth d (H, W), unit normal n (3, H, W), reference frame, facing
the camera). Candidates are stacked along a leading N axis: index 0 is always the current plane.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .camera import nearest_network_scale
from .candidates import checkerboard_index, first_argmin, propose_candidates
from .context import StageContext, build_context, make_view_tensors, rgb_to_gray
from .options import PatchMatchOptions
from .planar_prior import (
    PRIOR_CELL_PX,
    PRIOR_CONFIDENT_FRACTION,
    PRIOR_MAX_OBLIQUITY_DEG,
    PRIOR_SIGMA_NORMAL_DEG,
    PRIOR_SIGMA_REL_DEPTH,
    planar_prior,
    prior_penalty,
)
from .plane_init import (
    UPSAMPLE_SIGMA_COLOR,
    UPSAMPLE_SIGMA_SPATIAL,
    bilateral_upsample_planes,
    init_planes,
    random_depths,
    upsample_planes,
)
from .scorers import Planes, Support, gather_views
from .scoring import adaptive_support_slots, learned_score, ncc_to_score
from .search_space import (
    CHECKERBOARD_REGIONS,
    LOCAL_PROPAGATION,
    LOCAL_REGIONS,
    NUM_CANDIDATES,
    NUM_PERTURBED,
    NUM_PERTURBED_LOCAL,
    NUM_PERTURBED_SEPARATE,
    PROPAGATION_OFFSETS,
    is_local_stage,
    num_candidates,
    num_perturbed,
)
from .source_masks import mask_source_scores
from .types import SceneMeta, StageMaps, StageProblem
from .view_selection import (
    JOINT_BAD_COST,
    JOINT_GOOD_COST,
    JOINT_GOOD_DECAY,
    JOINT_MAX_BAD,
    JOINT_MIN_GOOD,
    JOINT_PRIOR,
    JOINT_SIGMA,
    NCC_VIEW_SIGMA,
    ViewSelection,
    geometric_priors,
    joint_view_selection,
    select_views,
)

__all__ = [
    # this module
    "CANDIDATE_TEMPERATURE", "IterationResult", "geometric_errors", "geometric_weight", "patchmatch_iteration",
    "photometric_scores", "iteration_support", "choose_candidates", "reconstruct_views", "run_stage", "stage_generator", "stage_seed",
    # re-exported from their modules
    "CHECKERBOARD_REGIONS", "LOCAL_PROPAGATION", "LOCAL_REGIONS", "NUM_CANDIDATES", "NUM_PERTURBED",
    "NUM_PERTURBED_LOCAL", "NUM_PERTURBED_SEPARATE", "PROPAGATION_OFFSETS", "is_local_stage", "num_candidates",
    "num_perturbed", "StageContext", "build_context", "make_view_tensors", "rgb_to_gray",
    "UPSAMPLE_SIGMA_COLOR", "UPSAMPLE_SIGMA_SPATIAL", "bilateral_upsample_planes", "init_planes", "random_depths",
    "upsample_planes", "checkerboard_index", "first_argmin", "propose_candidates", "PRIOR_CELL_PX",
    "PRIOR_CONFIDENT_FRACTION", "PRIOR_MAX_OBLIQUITY_DEG", "PRIOR_SIGMA_NORMAL_DEG", "PRIOR_SIGMA_REL_DEPTH",
    "planar_prior", "prior_penalty", "JOINT_BAD_COST", "JOINT_GOOD_COST", "JOINT_GOOD_DECAY", "JOINT_MAX_BAD",
    "JOINT_MIN_GOOD", "JOINT_PRIOR", "JOINT_SIGMA", "NCC_VIEW_SIGMA", "ViewSelection", "geometric_priors",
    "joint_view_selection", "select_views",
]

#: temperature of the candidate-selection softmax over -score (training policy)
CANDIDATE_TEMPERATURE = 1.0


# ------------------------------------------------------------------------------------------------
# Scoring
# ------------------------------------------------------------------------------------------------


def photometric_scores(
    ctx: StageContext,
    planes: Planes,
    support: Support,
    need_corr: bool = False,
    selected: Tensor | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Per-view photometric log-disbelief (S, N, H, W) in [0, S_max] of candidate planes (N) with
    supporting pixels `support` (dense or compact), by the stage's scorer. Also returns the
    learned correlations of candidate 0 (S, G, H, W) when need_corr (learned scorer; None for ncc).

    selected (k, H, W): score against those per-pixel sources only, (k, N, H, W) (fused kernels
    warp just those; plain paths compute all and gather).
    """
    o = ctx.options
    if selected is None:
        raw = ctx.scorer.full(planes, support)
    else:
        raw = ctx.scorer.selected(planes, support, selected)
    if o.scorer == "ncc":
        return mask_source_scores(ncc_to_score(raw, o.score_max), planes.depth, ctx.src_mask,
                                  ctx.mask_projection, o.score_max, selected), None
    score = mask_source_scores(learned_score(ctx.model, raw), planes.depth, ctx.src_mask,
                               ctx.mask_projection, o.score_max, selected)
    return score, (raw[:, 0] if need_corr else None)


def geometric_errors(ctx: StageContext, depth: Tensor, selected: Tensor | None = None) -> Tensor | None:
    """Capped forward-backward reprojection errors min(E_i, G_max) (S, N, H, W) of candidate
    depths (N, H, W) through the sources' previous-stage depth (G_max where missing/invalid), or
    None when geometric consistency is off for this stage. With selected (k, H, W) per-pixel
    source indices: (k, N, H, W) through those sources only (the fused CPU kernel computes just
    those when every source has a map of one size; otherwise all are computed and gathered)."""
    if ctx.reprojection is None:
        return None
    planes = Planes(depth)
    if selected is None:
        e = ctx.reprojection.full(planes)
    else:
        e = ctx.reprojection.selected(planes, None, selected)
    return e.clamp_max(ctx.options.geometric_max_px)



def geometric_weight(options: PatchMatchOptions) -> float:
    """Weight w of min(E, G_max) in the candidate score. learned: options.resolved_geometric_weight().
    ncc: the resolved weight is relative to the ACMM cost 1 - NCC in [0, 2] (ACMM: 0.2), so it is
    scaled by S_max / 2 like the photometric score."""
    w = options.resolved_geometric_weight()
    if options.scorer == "ncc":
        w = w * options.score_max / 2.0
    return w


@dataclass
class IterationResult:
    """One PatchMatch iteration's output.

    depth (H, W), normal (3, H, W), visibility (S, H, W), score (H, W): the selected planes.
    candidate_depth (N, H, W), candidate_normal (N, 3, H, W), candidate_score (N, H, W): all
    scored candidates (for the training losses); chosen (H, W) int64 candidate index.
    candidate_log_prob (H, W) and view_log_prob (H, W): log-probabilities of the chosen
    candidate / view selection under the policies (only when sampled, else None); both carry
    gradients w.r.t. features, support weights and network outputs when grad is enabled.
    """

    depth: Tensor
    normal: Tensor
    visibility: Tensor
    score: Tensor
    candidate_depth: Tensor
    candidate_normal: Tensor
    candidate_score: Tensor
    chosen: Tensor
    candidate_log_prob: Tensor | None = None
    view_log_prob: Tensor | None = None


def patchmatch_iteration(
    ctx: StageContext,
    depth: Tensor,
    normal: Tensor,
    iteration: int,
    generator: torch.Generator | None = None,
    sample: bool = False,
    epsilon: float = 0.0,
    prev_visibility: Tensor | None = None,
) -> IterationResult:
    """One PatchMatch iteration: view selection, propagation, scoring, selection.

    depth (H, W), normal (3, H, W): current planes. iteration: index within the stage (controls
    the perturbation size). sample=False: argmin selection (inference). sample=True (training):
    views by Gumbel top-k from the view logits, candidate by epsilon-greedy over
    softmax(-score / CANDIDATE_TEMPERATURE) (sampled with probability `epsilon`, else argmin);
    log-probabilities returned. prev_visibility (S, H, W): the previous iteration's view weights,
    the prior of view_selection 'joint' (inference only; training keeps the per-plane selection).
    Scores: S = sum_i v_i (S_pho_i + w min(E_i, G_max)) (paper Eq. 5, w = resolved geometric
    weight; the geometric part only when the context has previous-stage source depths).
    """
    o = ctx.options
    checker = o.propagation == "checkerboard"
    joint = o.view_selection == "joint" and o.scorer == "ncc" and not sample
    if not checker:
        cd, cn = propose_candidates(ctx, depth, normal, iteration, generator)
    support = iteration_support(ctx, generator)
    # View selection needs the current plane on every source; the other candidates are scored
    # on the k selected views only (the others get zero visibility, so scoring them would be
    # wasted work: (S - k) / S of the warps, and for the learned scorer of its MLP too).
    cur_d = depth.clamp(*ctx.depth_range)[None]
    pho0, corr0 = photometric_scores(ctx, Planes(cur_d, normal[None]), support, need_corr=o.scorer == "learned")
    sel = select_views(ctx, pho0[:, 0], corr0, depth, normal, sample=sample, generator=generator)
    vis_sel = sel.visibility.gather(0, sel.selected)  # k x H x W
    pho0_sel = pho0[:, 0].gather(0, sel.selected)[:, None]  # k x 1 x H x W
    geo0 = None
    if checker:
        # the sampling regions rank the neighbours by the current planes' own aggregated cost
        geo0 = geometric_errors(ctx, cur_d, sel.selected)
        total0 = pho0_sel if geo0 is None else pho0_sel + geometric_weight(o) * geo0
        cost0 = (vis_sel[:, None] * total0).sum(dim=0)[0]
        cd, cn = propose_candidates(ctx, depth, normal, iteration, generator, cost=cost0)
    if joint:
        sel, vis_sel, pho_sel = _joint_selection_scores(ctx, cd, cn, support, pho0, iteration, sel, prev_visibility)
        if checker and geo0 is not None:
            geo0 = geometric_errors(ctx, cur_d, sel.selected)
    else:
        pho_rest, _ = photometric_scores(ctx, Planes(cd[1:], cn[1:]), support, selected=sel.selected)
        pho_sel = torch.cat([pho0_sel, pho_rest], dim=1)  # k x N x H x W
    total = pho_sel
    if checker:
        geo_rest = geometric_errors(ctx, cd[1:], sel.selected)
        geo = None if geo0 is None else torch.cat([geo0, geo_rest], dim=1)
    else:
        geo = geometric_errors(ctx, cd, sel.selected)  # k x N x H x W
    if geo is not None:
        total = total + geometric_weight(o) * geo
    score = (vis_sel[:, None] * total).sum(dim=0)  # N x H x W
    if ctx.prior is not None:
        score = score + prior_penalty(ctx, cd, cn)
    chosen, cand_lp = choose_candidates(score, sample, epsilon, generator)
    idx = chosen[None]
    return IterationResult(
        depth=torch.gather(cd, 0, idx)[0].detach(),
        normal=torch.gather(cn, 0, idx[:, None].expand(1, 3, -1, -1))[0].detach(),
        visibility=sel.visibility,
        score=torch.gather(score, 0, idx)[0],
        candidate_depth=cd,
        candidate_normal=cn,
        candidate_score=score,
        chosen=chosen,
        candidate_log_prob=cand_lp,
        view_log_prob=sel.log_prob,
    )


def iteration_support(ctx: StageContext, generator: torch.Generator | None = None) -> Support:
    """The supporting pixels of one iteration: the context's dense support, or with
    adaptive_sampling_k < 8 a drawn subset (k of the 8 non-centre supports of the 3x3 pattern;
    the same fraction of a denser window), compact (Support.slots)."""
    o = ctx.options
    support = Support(ctx.offsets, ctx.support)
    Q = ctx.offsets.shape[0]
    if o.adaptive_sampling_k < 8 and Q > 1:
        keep = max(1, round(o.adaptive_sampling_k * (Q - 1) / 8))
        drawn = adaptive_support_slots(ctx.support, keep, generator, centre=Q // 2)
        if drawn is not None:
            support = Support(ctx.offsets, drawn[1], slots=drawn[0])
    return support


def _joint_selection_scores(
    ctx: StageContext, cd: Tensor, cn: Tensor, support: Support, pho0: Tensor, iteration: int,
    sel: ViewSelection, prev_visibility: Tensor | None,
) -> tuple[ViewSelection, Tensor, Tensor]:
    """view_selection 'joint': the propagated planes scored on every source, the views chosen
    from all those hypotheses (`joint_view_selection`, falling back to `sel`), the perturbed
    planes scored on the chosen views. pho0 (S, 1, H, W): the current plane on every source.
    Returns (selection, its visibility of the k selected (k, H, W), photometric scores
    (k, N, H, W) of all candidates on them)."""
    o = ctx.options
    P = num_candidates(o, ctx.stage) - 1 - num_perturbed(o, ctx.stage)
    pho_prop, _ = photometric_scores(ctx, Planes(cd[1 : P + 1], cn[1 : P + 1]), support)
    sel = joint_view_selection(ctx, torch.cat([pho0, pho_prop], dim=1), iteration, sel, prev_visibility)
    vis_sel = sel.visibility.gather(0, sel.selected)
    pho_pert, _ = photometric_scores(ctx, Planes(cd[P + 1 :], cn[P + 1 :]), support, selected=sel.selected)
    pho_sel = torch.cat([gather_views(torch.cat([pho0, pho_prop], dim=1), sel.selected), pho_pert], dim=1)
    return sel, vis_sel, pho_sel


def choose_candidates(
    score: Tensor, sample: bool, epsilon: float, generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Candidate choice (H, W) int64 from scores (N, H, W): argmin (inference), or with `sample`
    epsilon-greedy over softmax(-score / CANDIDATE_TEMPERATURE) (a Gumbel-max draw with
    probability epsilon, else argmin) and the chosen candidate's log-probability (H, W)."""
    if not sample:
        return first_argmin(score.detach()), None
    logp = torch.log_softmax(-score / CANDIDATE_TEMPERATURE, dim=0)
    greedy = first_argmin(score.detach())
    u = torch.rand(greedy.shape, generator=generator, device=greedy.device)
    gum = torch.rand(score.shape, generator=generator, device=greedy.device).clamp(1e-12, 1 - 1e-7)
    drawn = torch.argmax(logp.detach() - torch.log(-torch.log(gum)), dim=0)
    chosen = torch.where(u < epsilon, drawn, greedy)
    return chosen, torch.gather(logp, 0, chosen[None])[0]


# ------------------------------------------------------------------------------------------------
# Stage and scene drivers
# ------------------------------------------------------------------------------------------------


def stage_seed(seed: int, stage: int, view: int) -> int:
    """Seed of the random initialisation and perturbations of one (stage, view) problem.

    The one derivation of patchflow: `run_stage` as a library and the service's stage task both
    use it, so they give the same maps for the same options. It depends on
    `PatchMatchOptions.seed`, the stage and the reference view index only, so results do not
    depend on which worker runs a task or in which order tasks run. Distinct for every stage
    < 7919 and view < 104 729 of one seed (7919 and 104 729 are primes).
    """
    return int(seed) * 1_000_003 + int(stage) * 7919 + int(view) * 104_729


def stage_generator(options: PatchMatchOptions, stage: int, device, view: int = 0) -> torch.Generator:
    """torch.Generator on `device` seeded with `stage_seed(options.seed, stage, view)`."""
    g = torch.Generator(device=device)
    g.manual_seed(stage_seed(options.seed, stage, view))
    return g


def run_stage(
    options: PatchMatchOptions, problem: StageProblem, model=None, generator: torch.Generator | None = None
) -> StageMaps:
    """Run all iterations of one stage for one reference view (inference, no gradients).

    Stage 0 starts from random planes; later stages from the nearest-upsampled `prev_ref`.
    Geometric consistency uses `prev_sources` when options.geometric_consistency and stage > 0.
    generator: default `stage_generator(options, problem.stage, device, problem.extra["view"])`
    (view 0 when `extra` names none).
    Returns StageMaps at the reference view's resolution.
    """
    dev = problem.ref.image.device
    if generator is None:
        generator = stage_generator(options, problem.stage, dev, problem.extra.get("view", 0))
    with torch.no_grad():
        ctx = build_context(options, problem, model)
        if options.planar_prior and problem.stage > 0 and problem.prev_ref is not None:
            ctx.prior = planar_prior(ctx, problem.prev_ref)
        if problem.stage == 0 or problem.prev_ref is None:
            depth, normal = init_planes(ctx, generator)
        else:
            depth, normal = upsample_planes(problem.prev_ref, ctx, generator)
        n_iter = options.iterations_per_scale[problem.stage]
        res = None
        for it in range(n_iter):
            res = patchmatch_iteration(ctx, depth, normal, it, generator,
                                       prev_visibility=None if res is None else res.visibility)
            depth, normal = res.depth, res.normal
        return StageMaps(
            depth=depth.float().contiguous(),
            normal=normal.float().contiguous(),
            visibility=res.visibility.float().contiguous(),
            score=res.score.float().contiguous(),
        )


def reconstruct_views(
    options: PatchMatchOptions,
    meta: SceneMeta,
    images: list[np.ndarray],
    model=None,
    views: list[int] | None = None,
    progress=None,
    device: str | torch.device = "cpu",
) -> dict[int, StageMaps]:
    """All stages for the given views (default meta.ref_views), everything in memory.

    images: per scene view (index as in meta) (H, W, 3) uint8 RGB at working size (entries of
    views nobody uses may be None). Stage-major: every view finishes stage k before any starts
    stage k + 1, so geometric consistency sees the sources' stage-k maps (a source outside
    `views` has none and contributes the constant G_max). learned: features via model.extract.
    progress: optional callable(stage, view) called after each (stage, view).
    Returns the finest-stage maps per view.
    """
    views = list(meta.ref_views if views is None else views)
    needed = sorted(set(views) | {j for v in views for j in meta.sources(v)})
    feats: dict[int, tuple[list[Tensor], list[Tensor]]] = {}
    if options.scorer == "learned":
        if model is None:
            raise ValueError("scorer 'learned' needs a model")
        with torch.no_grad():
            for j in needed:
                img = torch.from_numpy(np.ascontiguousarray(images[j])).to(device).permute(2, 0, 1).float()[None] / 255
                f, c = model.extract(img)
                feats[j] = ([x[0] for x in f], [x[0] for x in c])
    prev: dict[int, StageMaps] = {}
    for stage, scale in enumerate(options.scales):
        cur: dict[int, StageMaps] = {}
        si = nearest_network_scale(scale) if options.scorer == "learned" else None

        def vt(j):
            f = c = None
            if si is not None:
                f, c = feats[j][0][si], feats[j][1][si]
            return make_view_tensors(images[j], meta.K[j], meta.cam_T_world[j], scale, f, c, device)

        cache = {j: vt(j) for j in needed}
        for v in views:
            srcs = meta.sources(v)
            problem = StageProblem(
                stage=stage,
                ref=cache[v],
                sources=[cache[j] for j in srcs],
                depth_range=(float(meta.depth_ranges[v][0]), float(meta.depth_ranges[v][1])),
                prev_ref=prev.get(v),
                prev_sources=[prev.get(j) for j in srcs] if stage > 0 else None,
                extra={"view": v},
            )
            cur[v] = run_stage(options, problem, model)
            if progress is not None:
                progress(stage, v)
        prev = cur
    return prev
