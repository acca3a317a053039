"""Engine options of issue 11 on the synthetic planar scenes of test_patchmatch: adaptive
checkerboard propagation, separate random refinement, multi-hypothesis joint view selection and
joint bilateral plane upsampling."""
from __future__ import annotations

import pytest
import torch

from patchflow.pipeline.candidates import checkerboard_index, propose_candidates
from patchflow.pipeline.context import build_context
from patchflow.pipeline.options import PatchMatchOptions
from patchflow.pipeline.patchmatch import run_stage
from patchflow.pipeline.plane_init import init_planes, upsample_planes
from patchflow.pipeline.search_space import CHECKERBOARD_REGIONS, num_candidates
from patchflow.pipeline.types import StageMaps
from patchflow.pipeline.view_selection import ViewSelection, joint_view_selection

from .test_patchmatch import _problem, _rel_err, planar_scene


@pytest.fixture(scope="module")
def scene():
    return planar_scene()


def _ctx(scene, device, **kw):
    opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(1,), **kw)
    return build_context(opts, _problem(scene, device=device))


def test_checkerboard_regions_sample_the_other_colour():
    assert len(CHECKERBOARD_REGIONS) == 8
    assert [len(r) for r in CHECKERBOARD_REGIONS] == [7] * 4 + [11] * 4
    for reg in CHECKERBOARD_REGIONS:
        assert len(set(reg)) == len(reg)
        assert all((abs(dx) + abs(dy)) % 2 == 1 for dx, dy in reg)
    # the four near regions are disjoint and each opens in its own direction
    near = [set(r) for r in CHECKERBOARD_REGIONS[:4]]
    assert sum(len(r) for r in near) == len(set().union(*near))
    assert max(max(abs(dx), abs(dy)) for reg in CHECKERBOARD_REGIONS for dx, dy in reg) == 23


def test_checkerboard_index_picks_the_lowest_cost_neighbour(scene, device):
    ctx = _ctx(scene, device, propagation="checkerboard")
    H, W = ctx.H, ctx.W
    cost = torch.ones(H, W, device=device)
    v0, u0 = 10, 20
    cost[v0, u0] = 0.0
    index = checkerboard_index(ctx, cost)
    assert index.shape == (8, H * W)
    target = v0 * W + u0
    # below the low pixel: the 'up' near region (0, -1) and the 'up' far strip (0, -5) see it
    assert index[0, (v0 + 1) * W + u0] == target
    assert index[4, (v0 + 5) * W + u0] == target
    # (v0 + 3, u0 + 2) is in the up-V (dx=-2, dy=-3); a pixel of the same colour never picks it
    assert index[0, (v0 + 3) * W + u0 + 2] == target
    assert not (index[:, (v0 + 2) * W + u0] == target).any()
    assert not (index[:, v0 * W + u0 + 2] == target).any()


def test_candidate_counts_and_separate_refinement(scene, device):
    ctx = _ctx(scene, device, propagation="checkerboard", refinement="separate")
    assert num_candidates(ctx.options) == 1 + 8 + 6
    assert num_candidates(PatchMatchOptions(propagation="fixed", refinement="paired")) == 17
    g = torch.Generator(device=device).manual_seed(0)
    d, n = init_planes(ctx, g)
    with pytest.raises(ValueError, match="cost"):
        propose_candidates(ctx, d, n, 0, g)
    cd, cn = propose_candidates(ctx, d, n, 0, g, cost=torch.rand(ctx.H, ctx.W, device=device))
    assert cd.shape[0] == cn.shape[0] == 15
    # last two: (random depth, current normal), (current depth, random normal)
    assert torch.equal(cn[-2], n) and not torch.equal(cd[-2], d)
    assert torch.equal(cd[-1], d) and not torch.equal(cn[-1], n)
    torch.testing.assert_close(cn.norm(dim=1), torch.ones(15, ctx.H, ctx.W, device=device))


@pytest.mark.parametrize("propagation", ["checkerboard", "fixed"])
def test_local_last_stage_keeps_near_neighbours_and_perturbations(scene, device, propagation):
    """last_stage_search 'local': the last of several stages proposes the current plane, 4 near
    neighbours and 3 perturbations of the current plane (no random plane); other stages and a
    single stage keep the full set."""
    opts = PatchMatchOptions(scales=(0.5, 1.0), iterations_per_scale=(1, 1), propagation=propagation,
                             refinement="separate", last_stage_search="local")
    full = 1 + (8 if propagation == "checkerboard" else 12) + 6
    assert num_candidates(opts) == num_candidates(opts, 0) == full
    assert num_candidates(opts, 1) == 1 + 4 + 3
    single = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(1,), last_stage_search="local")
    assert num_candidates(single, 0) == 1 + 8 + 6
    # preset `full`: a second stage at the last scale refines locally too, the stages before it
    # at other scales keep the full search
    twice = PatchMatchOptions(scales=(0.25, 0.5, 1.0, 1.0), iterations_per_scale=(1, 1, 1, 1),
                              propagation=propagation, refinement="separate", last_stage_search="local")
    assert [num_candidates(twice, s) for s in range(4)] == [full, full, 8, 8]
    ctx = build_context(opts, _problem(scene, stage=1, device=device))
    g = torch.Generator(device=device).manual_seed(0)
    d, n = init_planes(ctx, g)
    cd, cn = propose_candidates(ctx, d, n, 0, g, cost=torch.rand(ctx.H, ctx.W, device=device))
    assert cd.shape[0] == cn.shape[0] == 8
    assert torch.equal(cd[0], d) and torch.equal(cn[0], n)
    # (d', n), (d, n'), (d', n'): the current normal / depth kept in turn, no random plane
    assert torch.equal(cn[5], n) and not torch.equal(cd[5], d)
    assert torch.equal(cd[6], d) and not torch.equal(cn[6], n)
    assert not torch.equal(cd[7], d) and not torch.equal(cn[7], n)
    torch.testing.assert_close(cn.norm(dim=1), torch.ones(8, ctx.H, ctx.W, device=device))
    # after a coarse stage, a local last stage refines the upsampled planes (on this small
    # scene from ~0.22 to ~0.67 (checkerboard) / ~0.56 (fixed) within 1 %; a full one ~0.72 / ~0.70)
    coarse = run_stage(opts.model_copy(update={"iterations_per_scale": (6, 1)}),
                       _problem(scene, scale=0.5, device=device))
    start = torch.nn.functional.interpolate(coarse.depth[None, None], scale_factor=2, mode="nearest")[0, 0]
    good = {"start": float((_rel_err(start, scene[3][0]) < 0.01).float().mean())}
    for search in ("full", "local"):
        o = opts.model_copy(update={"iterations_per_scale": (6, 2), "last_stage_search": search})
        m = run_stage(o, _problem(scene, stage=1, prev_ref=coarse, device=device))
        good[search] = float((_rel_err(m.depth, scene[3][0]) < 0.01).float().mean())
    assert good["local"] > 2 * good["start"] and good["local"] > good["full"] - 0.15, good


def test_checkerboard_propagation_recovers_the_plane_faster(scene, device):
    def rel(iters, **kw):
        opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(iters,), num_selected_views=2, **kw)
        return _rel_err(run_stage(opts, _problem(scene, device=device)).depth, scene[3][0])

    fixed2 = float((rel(2, propagation="fixed") < 0.01).float().mean())
    checker2 = float((rel(2, propagation="checkerboard") < 0.01).float().mean())
    assert checker2 > fixed2 + 0.05, (checker2, fixed2)
    r6 = rel(6, propagation="checkerboard", refinement="separate")
    assert (r6 < 0.03).float().mean() > 0.85 and r6.median() < 0.01, ((r6 < 0.03).float().mean(), r6.median())


def test_joint_view_selection_drops_a_bad_source_and_uses_the_prior(scene, device):
    ctx = _ctx(scene, device, view_selection="joint", num_selected_views=2)
    S, H, W = ctx.num_sources, ctx.H, ctx.W
    assert S == 2
    smax = ctx.options.score_max
    # source 0 matches every hypothesis badly (1 - NCC = 1.6), source 1 well (0.2)
    pho = torch.empty(S, 9, H, W, device=device)
    pho[0] = 1.6 * smax / 2
    pho[1] = 0.2 * smax / 2
    fb = ViewSelection(visibility=torch.full((S, H, W), 0.5, device=device),
                       selected=torch.stack([torch.zeros(H, W, dtype=torch.long, device=device),
                                             torch.ones(H, W, dtype=torch.long, device=device)]))
    sel = joint_view_selection(ctx, pho, 0, fb)
    torch.testing.assert_close(sel.visibility[1], torch.ones(H, W, device=device))
    torch.testing.assert_close(sel.visibility[0], torch.zeros(H, W, device=device))
    # both good, source 1 slightly better; the prior on source 0 makes it the heavier one
    pho[0] = 0.25 * smax / 2
    prior = torch.zeros(S, H, W, device=device)
    prior[0] = 1.0
    a = joint_view_selection(ctx, pho, 0, fb)
    b = joint_view_selection(ctx, pho, 0, fb, prev_visibility=prior)
    assert (a.visibility[1] > a.visibility[0]).all() and (b.visibility[0] > b.visibility[1]).all()
    # no source passes (all bad): the fallback selection is kept
    pho[:] = 1.9 * smax / 2
    c = joint_view_selection(ctx, pho, 0, fb)
    assert torch.equal(c.visibility, fb.visibility) and torch.equal(c.selected, fb.selected)


def test_learned_scorer_ignores_joint_view_selection(scene, device):
    """'joint' is the default view selection; the learned scorer keeps its view network, so the
    same learned stage gives the same maps with either setting."""
    from .test_patchmatch import TinyModel, _feature_problem

    model = TinyModel().to(device)
    base = dict(scorer="learned", scales=(1.0,), iterations_per_scale=(2,), num_selected_views=2, fused_kernel="off")
    assert PatchMatchOptions(**base).view_selection == "joint"
    a = run_stage(PatchMatchOptions(**base), _feature_problem(scene, device), model=model)
    b = run_stage(PatchMatchOptions(**base, view_selection="current"), _feature_problem(scene, device), model=model)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.visibility, b.visibility)


def test_joint_view_selection_recovers_the_plane(device):
    sc = planar_scene(n_views=4, seed=1)
    opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(6,), num_selected_views=2,
                             propagation="checkerboard", view_selection="joint")
    maps = run_stage(opts, _problem(sc, device=device))
    rel = _rel_err(maps.depth, sc[3][0])
    assert (rel < 0.03).float().mean() > 0.8 and rel.median() < 0.01, ((rel < 0.03).float().mean(), rel.median())
    torch.testing.assert_close(maps.visibility.sum(0).cpu(), torch.ones(36, 48))
    assert ((maps.visibility > 0).sum(0) <= 2).all()


def test_bilateral_upsampling_keeps_planes_exact(device):
    sc = planar_scene(h=72, w=96, seed=3)
    coarse = build_context(PatchMatchOptions(scales=(0.5,), iterations_per_scale=(1,)), _problem(sc, scale=0.5, device=device))
    n = torch.tensor(sc[4], dtype=torch.float32, device=device)
    rho = -float(n[2]) * 2.0  # the plane passes through (0, 0, 2) of view 0
    d_c = -rho / torch.einsum("i,ihw->hw", n, coarse.rays)
    prev = StageMaps(depth=d_c, normal=n[:, None, None].expand(3, *d_c.shape).clone(),
                     visibility=torch.zeros(2, *d_c.shape, device=device), score=torch.zeros_like(d_c))
    gt = torch.as_tensor(sc[3][0], dtype=torch.float32, device=device)
    errs = {}
    for mode in ("nearest", "bilateral"):
        opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(1,), upsampling=mode)
        ctx = build_context(opts, _problem(sc, stage=1, prev_ref=prev, device=device))
        d, nn = upsample_planes(prev, ctx)
        assert d.shape == (72, 96) and nn.shape == (3, 72, 96)
        errs[mode] = float(((d - gt).abs() / gt).max())
    assert errs["bilateral"] < 1e-4 < errs["nearest"], errs


def _coarse_plane_maps(sc, score, device):
    coarse = build_context(PatchMatchOptions(scales=(0.5,), iterations_per_scale=(1,)), _problem(sc, scale=0.5, device=device))
    n = torch.tensor(sc[4], dtype=torch.float32, device=device)
    d_c = -(-float(n[2]) * 2.0) / torch.einsum("i,ihw->hw", n, coarse.rays)
    return StageMaps(depth=d_c, normal=n[:, None, None].expand(3, *d_c.shape).clone(),
                     visibility=torch.zeros(2, *d_c.shape, device=device), score=score(d_c)), n


def test_planar_prior_fits_the_plane_of_confident_pixels(device):
    from patchflow.pipeline.planar_prior import planar_prior, prior_penalty

    sc = planar_scene(h=72, w=96, seed=3)

    def sparse_confident(d):
        s = torch.full_like(d, 3.0)  # above 0.15 S_max = 0.6: not a vertex
        s[::3, ::3] = 0.1
        return s

    prev, n = _coarse_plane_maps(sc, sparse_confident, device)
    opts = PatchMatchOptions(scales=(0.5, 1.0), iterations_per_scale=(1, 1), planar_prior=True,
                             propagation="fixed", refinement="paired", last_stage_search="full")
    ctx = build_context(opts, _problem(sc, stage=1, prev_ref=prev, device=device))
    d_p, n_p, mask = planar_prior(ctx, prev)
    gt = torch.as_tensor(sc[3][0], dtype=torch.float32, device=device)
    assert mask.float().mean() > 0.7
    assert float(((d_p - gt).abs() / gt)[mask].max()) < 1e-4
    assert float((n_p * n[:, None, None]).sum(0)[mask].min()) > 0.9999
    ctx.prior = (d_p, n_p, mask)
    pen = prior_penalty(ctx, torch.stack([gt, gt * 1.1]), torch.stack([n_p, n_p]))
    assert float(pen[0].max()) < 1e-3
    full = opts.planar_prior_weight * opts.score_max / 2
    torch.testing.assert_close(pen[1][mask], torch.full_like(pen[1][mask], full), atol=1e-3, rtol=0)
    assert float(pen[1].masked_fill(mask, 0.0).abs().max()) == 0.0
    # with the prior the plane joins the candidates (one more than without)
    g = torch.Generator(device=device).manual_seed(0)
    dd, nn = init_planes(ctx, g)
    cd, _ = propose_candidates(ctx, dd, nn, 0, g)
    assert cd.shape[0] == num_candidates(opts) + 1
    torch.testing.assert_close(cd[-1][mask], d_p[mask].clamp(1.0, 4.0))
    # no confident pixel: no prior
    prev_bad, _ = _coarse_plane_maps(sc, lambda d: torch.full_like(d, 3.0), device)
    assert planar_prior(ctx, prev_bad) is None


def test_planar_prior_stage_recovers_the_plane(device):
    """A coarse pass right only at its confident pixels (garbage elsewhere): one iteration with
    the planar prior puts nearly every covered pixel on the plane, without it far fewer."""
    from patchflow.pipeline.planar_prior import planar_prior

    sc = planar_scene(h=72, w=96, seed=3)
    conf = lambda d: torch.where(  # noqa: E731
        (torch.arange(d.shape[0], device=d.device)[:, None] % 4 == 0)
        & (torch.arange(d.shape[1], device=d.device)[None, :] % 4 == 0), 0.1, 3.0).to(d.dtype)
    prev, _ = _coarse_plane_maps(sc, conf, device)
    g = torch.Generator(device=device).manual_seed(1)
    junk = 1.0 + 3.0 * torch.rand(prev.depth.shape, generator=g, device=device)
    prev = StageMaps(depth=torch.where(prev.score < 1.0, prev.depth, junk), normal=prev.normal,
                     visibility=prev.visibility, score=prev.score)
    # the paper's engine, so that the prior is what is measured (checkerboard propagation alone
    # already reaches ~0.8 of these pixels)
    base = dict(scales=(0.5, 1.0), iterations_per_scale=(1, 1), num_selected_views=2, propagation="fixed",
                refinement="paired", upsampling="nearest", last_stage_search="full")
    ctx = build_context(PatchMatchOptions(**base, planar_prior=True), _problem(sc, stage=1, prev_ref=prev, device=device))
    mask = planar_prior(ctx, prev)[2].cpu()
    assert mask.float().mean() > 0.7

    def frac(**kw):
        maps = run_stage(PatchMatchOptions(**base, **kw), _problem(sc, stage=1, prev_ref=prev, device=device))
        return float((_rel_err(maps.depth, sc[3][0])[mask] < 0.01).float().mean())

    with_prior, without = frac(planar_prior=True), frac()
    assert with_prior > 0.9 and with_prior > without + 0.3, (with_prior, without)
