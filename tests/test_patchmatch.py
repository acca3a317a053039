"""PatchMatch engine tests on tiny synthetic planar scenes made here with numpy (a textured plane
rendered into each camera by intersecting pixel rays with it): depth recovery with the ncc scorer,
stages with geometric consistency, determinism, the learned scorer with a tiny model, and the
training `sample` hook."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from patchflow.pipeline.candidates import propose_candidates
from patchflow.pipeline.context import build_context, make_view_tensors
from patchflow.pipeline.options import PatchMatchOptions
from patchflow.pipeline.patchmatch import patchmatch_iteration, reconstruct_views, run_stage
from patchflow.pipeline.plane_init import init_planes
from patchflow.pipeline.search_space import NUM_CANDIDATES
from patchflow.pipeline.types import SceneMeta, StageMaps, StageProblem


def _rodrigues(r):
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        return np.eye(3)
    k = r / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def _value_texture(s, t, rng_tex):
    """Smooth random texture at continuous plane coordinates (bilinear in a random lattice)."""
    n = rng_tex.shape[0]
    s = np.mod(s, n - 1)
    t = np.mod(t, n - 1)
    i, j = np.floor(s).astype(int), np.floor(t).astype(int)
    fs, ft = s - i, t - j
    a = rng_tex[j, i] * (1 - fs) + rng_tex[j, i + 1] * fs
    b = rng_tex[j + 1, i] * (1 - fs) + rng_tex[j + 1, i + 1] * fs
    return a * (1 - ft) + b * ft


def planar_scene(h=36, w=48, n_views=3, tilt_deg=20.0, z0=2.0, seed=0):
    """Views of one textured plane through the world origin's camera (view 0 = world frame).

    Returns K (3, 3), cam_T_world list, images list (H, W, 3) uint8, depths list (H, W), normal (3,)
    of the plane in view 0's frame.
    """
    rng = np.random.default_rng(seed)
    f = 0.9 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    lattice = rng.random((64, 64))
    a = math.radians(tilt_deg)
    n = np.array([0.0, math.sin(a), -math.cos(a)])
    rho = -n @ np.array([0.0, 0.0, z0])
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(n, e1)
    poses, images, depths = [], [], []
    for i in range(n_views):
        T = np.eye(4)
        if i > 0:
            T[:3, :3] = _rodrigues(rng.uniform(-0.04, 0.04, 3))
            T[:3, 3] = [0.22 * (1 if i % 2 else -1) * ((i + 1) // 2), 0.03 * rng.standard_normal(), 0.03 * rng.standard_normal()]
        world_T_cam = np.linalg.inv(T)
        C, Rw = world_T_cam[:3, 3], world_T_cam[:3, :3]
        v, u = np.mgrid[0:h, 0:w]
        rays = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
        rw = Rw @ rays
        lam = (-rho - n @ C) / (n @ rw)
        X = C[:, None] + lam * rw
        depths.append((lam * rays[2]).reshape(h, w))
        tex = _value_texture(X.T @ e1 * 12 + 20, X.T @ e2 * 12 + 20, lattice).reshape(h, w)
        images.append(np.repeat((tex * 255).round().astype(np.uint8)[..., None], 3, axis=2))
        poses.append(T)
    return K, poses, images, depths, n


def _problem(scene, stage=0, scale=1.0, prev_ref=None, prev_sources=None, device="cpu"):
    K, poses, images, _, _ = scene
    vts = [make_view_tensors(im, K, T, scale, device=device) for im, T in zip(images, poses)]
    return StageProblem(stage=stage, ref=vts[0], sources=vts[1:], depth_range=(1.0, 4.0), prev_ref=prev_ref, prev_sources=prev_sources)


@pytest.fixture(scope="module")
def scene():
    return planar_scene()


def _rel_err(depth, gt):
    gt = torch.as_tensor(gt, dtype=torch.float32)
    return ((depth.cpu() - gt).abs() / gt)


def test_make_view_tensors_scales_image_and_K(device):
    img = np.zeros((36, 48, 3), np.uint8)
    K = np.array([[40.0, 0, 23.5], [0, 40.0, 17.5], [0, 0, 1]])
    vt = make_view_tensors(img, K, np.eye(4), 0.5, features=torch.zeros(4, 9, 12), device=device)
    assert vt.hw == (18, 24)
    assert vt.features.shape == (4, 18, 24)
    torch.testing.assert_close(vt.K.cpu(), torch.tensor([[20.0, 0, 11.5], [0, 20.0, 8.5], [0, 0, 1]]))
    with pytest.raises(ValueError):
        make_view_tensors(img[..., 0], K, np.eye(4), 0.5)


def test_candidates_shape_and_range(scene, device):
    opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(1,), propagation="fixed", refinement="paired")
    ctx = build_context(opts, _problem(scene, device=device))
    g = torch.Generator(device=device).manual_seed(0)
    d, n = init_planes(ctx, g)
    cd, cn = propose_candidates(ctx, d, n, 0, g)
    assert cd.shape == (NUM_CANDIDATES, 36, 48) and cn.shape == (NUM_CANDIDATES, 3, 36, 48)
    assert NUM_CANDIDATES == 17
    assert torch.equal(cd[0], d.clamp(1.0, 4.0)) and torch.equal(cn[0], n)
    assert cd.min() >= 1.0 and cd.max() <= 4.0
    torch.testing.assert_close(cn.norm(dim=1), torch.ones(NUM_CANDIDATES, 36, 48))
    # a fronto-parallel neighbour plane propagates its own depth
    cd2, _ = propose_candidates(ctx, torch.full_like(d, 2.0), torch.tensor([0, 0, -1.0]).view(3, 1, 1).expand(3, 36, 48).clone(), 0, g)
    torch.testing.assert_close(cd2[1:13], torch.full_like(cd2[1:13], 2.0))


def test_run_stage_recovers_plane_ncc(scene, device):
    opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(6,), num_selected_views=2, fused_kernel="off")
    maps = run_stage(opts, _problem(scene, device=device))
    assert maps.depth.shape == (36, 48) and maps.normal.shape == (3, 36, 48)
    assert maps.visibility.shape == (2, 36, 48) and maps.score.shape == (36, 48)
    rel = _rel_err(maps.depth, scene[3][0])
    assert (rel < 0.03).float().mean() > 0.8, (rel < 0.03).float().mean()
    cos = (maps.normal.cpu() * torch.tensor(scene[4], dtype=torch.float32)[:, None, None]).sum(0)
    assert cos.median() > math.cos(math.radians(15))
    torch.testing.assert_close(maps.visibility.sum(0).cpu(), torch.ones(36, 48))


def test_fused_and_plain_engine_agree(scene, device):
    """The fused path (candidates scored on the selected views only) finds the planes the plain
    path (every view scored, then weighted by visibility) finds."""
    for k in (8, 3):  # k = 3: the fused path warps only the drawn supports (compact slots)
        base = dict(scales=(1.0,), iterations_per_scale=(4,), num_selected_views=1, adaptive_sampling_k=k)
        plain = run_stage(PatchMatchOptions(**base, fused_kernel="off"), _problem(scene, device=device))
        fused = run_stage(PatchMatchOptions(**base, fused_kernel="on"), _problem(scene, device=device))
        same = ((fused.depth - plain.depth).abs() <= 1e-4 * plain.depth).float().mean()
        assert same > 0.97, (k, same)
        assert _rel_err(fused.depth, scene[3][0]).median() < 0.03


def test_run_stage_deterministic_with_seed(scene, device):
    opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(2,), fused_kernel="off")
    a = run_stage(opts, _problem(scene, device=device))
    b = run_stage(opts, _problem(scene, device=device))
    assert torch.equal(a.depth, b.depth) and torch.equal(a.normal, b.normal)
    c = run_stage(opts.model_copy(update={"seed": 5}), _problem(scene, device=device))
    assert not torch.equal(a.depth, c.depth)


def test_adaptive_sampling_and_dense_window(scene, device):
    for upd in ({"adaptive_sampling_k": 3, "ncc_window_radius": 1}, {"ncc_window_radius": 1}, {"adaptive_sampling_k": 3}):
        opts = PatchMatchOptions(scales=(1.0,), iterations_per_scale=(6,), num_selected_views=2, fused_kernel="off", **upd)
        maps = run_stage(opts, _problem(scene, device=device))
        rel = _rel_err(maps.depth, scene[3][0])
        assert (rel < 0.03).float().mean() > 0.7, (upd, (rel < 0.03).float().mean())


def test_last_stage_window_checker_halves_the_window_at_the_last_scale(scene, device):
    """last_stage_window 'checker': the 5x5 window loses the samples of odd i + j (13 of 25 kept,
    the centre in the middle) at the stages at the last stage's scale only, and a stage there
    still recovers the plane; 'full' keeps all 25 everywhere."""
    from patchflow.pipeline.context import ncc_window_offsets

    opts = PatchMatchOptions()  # default: checker, scales 1/8 .. 1
    coarse = ncc_window_offsets(opts, 2)
    fine = ncc_window_offsets(opts, 3)
    assert coarse.shape == (25, 2) and fine.shape == (13, 2)
    assert fine[13 // 2].tolist() == [0, 0]
    assert ((fine // opts.ncc_window_step_px).sum(dim=1) % 2 == 0).all()
    assert {tuple(o) for o in fine.tolist()} <= {tuple(o) for o in coarse.tolist()}
    assert (fine.abs().max(dim=0).values == coarse.abs().max(dim=0).values).all()  # same footprint
    full = opts.model_copy(update={"last_stage_window": "full"})
    assert ncc_window_offsets(full, 3).shape == (25, 2)
    assert ncc_window_offsets(PatchMatchOptions(scales=(1.0,), iterations_per_scale=(4,)), 0).shape == (25, 2)
    one = PatchMatchOptions(scales=(0.5, 1.0, 1.0), iterations_per_scale=(2, 1, 1))
    assert [ncc_window_offsets(one, s).shape[0] for s in range(3)] == [25, 13, 13]
    assert ncc_window_offsets(opts.model_copy(update={"ncc_window_radius": 1}), 3).shape == (9, 2)
    # a stage at the last scale (stage 1 of 1/2, 1) with the checker window still finds the plane
    two = PatchMatchOptions(scales=(0.5, 1.0), iterations_per_scale=(6, 3), num_selected_views=2,
                            geometric_consistency=False, last_stage_search="full")
    first = run_stage(two, _problem(scene, stage=0, scale=0.5, device=device))
    second = run_stage(two, _problem(scene, stage=1, scale=1.0, prev_ref=first, device=device))
    rel = _rel_err(second.depth, scene[3][0])
    assert (rel < 0.03).float().mean() > 0.7, (rel < 0.03).float().mean()


def _meta(scene, sizes):
    K, poses, images, depths, _ = scene
    N = len(images)
    pairs = np.array([[j for j in range(N) if j != i] for i in range(N)], dtype=np.int64)
    return SceneMeta(
        names=[f"{i}.png" for i in range(N)], K=np.stack([K] * N), cam_T_world=np.stack(poses),
        sizes=np.tile(np.array(sizes), (N, 1)), original_sizes=np.tile(np.array(sizes), (N, 1)),
        depth_ranges=np.tile(np.array([1.0, 4.0]), (N, 1)), pairs=pairs,
        pair_scores=np.ones(pairs.shape), ref_views=list(range(N)),
    )


def test_reconstruct_views_geometric_consistency(device):
    sc = planar_scene(h=48, w=64, seed=2)
    meta = _meta(sc, (48, 64))
    opts = PatchMatchOptions(scales=(0.5, 1.0), iterations_per_scale=(6, 2), num_selected_views=2, fused_kernel="off")
    stages = []
    out = reconstruct_views(opts, meta, sc[2], progress=lambda s, v: stages.append((s, v)), device=device)
    assert stages == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]  # stage-major
    for v in range(3):
        assert out[v].depth.shape == (48, 64)
        rel = _rel_err(out[v].depth, sc[3][v])
        assert (rel < 0.03).float().mean() > 0.7, (v, (rel < 0.03).float().mean())
    # geometric term: consistent source depths make the true plane's score lower than without
    K, poses, images, depths, n = sc
    gt = [StageMaps(torch.tensor(d, dtype=torch.float32), torch.tensor(n, dtype=torch.float32)[:, None, None].expand(3, 48, 64).clone(),
                    torch.ones(2, 48, 64) / 2, torch.zeros(48, 64)) for d in depths]
    pb = _problem(sc, stage=1, prev_ref=gt[0], prev_sources=gt[1:], device=device)
    ctx = build_context(opts, pb)
    assert ctx.use_geometric
    from patchflow.pipeline.patchmatch import geometric_errors

    e_true = geometric_errors(ctx, gt[0].depth[None].to(device))
    e_off = geometric_errors(ctx, 1.3 * gt[0].depth[None].to(device))
    assert e_true.median() < 0.1 and e_off.median() > 1.0
    ctx_off = build_context(opts.model_copy(update={"geometric_consistency": False}), pb)
    assert not ctx_off.use_geometric
    # through per-pixel selected sources: the fused kernel equals the full result gathered
    sel = torch.stack([torch.ones(48, 64, dtype=torch.int64), torch.zeros(48, 64, dtype=torch.int64)]).to(device)
    sel[:, :, ::2] = sel.flip(0)[:, :, ::2]
    d = torch.stack([gt[0].depth, 1.1 * gt[0].depth]).to(device)
    full = geometric_errors(ctx, d)
    want = full.gather(0, sel[:, None].expand(-1, 2, -1, -1))
    ctx_fused = build_context(opts.model_copy(update={"fused_kernel": "on"}), pb)
    torch.testing.assert_close(geometric_errors(ctx_fused, d, sel), want, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(geometric_errors(ctx, d, sel), want)  # plain: gather


class TinyModel(nn.Module):
    """Smallest model with the engine's interface (num_groups, photometric_score, view_logits)."""

    def __init__(self, groups=2, priors=3, score_max=4.0):
        super().__init__()
        self.num_groups = groups
        self.num_priors = priors
        self.score_max = score_max
        self.pho = nn.Linear(groups, 1)
        self.view = nn.Linear(groups + priors, 1)
        with torch.no_grad():
            self.pho.weight.fill_(-8.0)
            self.pho.bias.fill_(2.0)

    def photometric_score(self, corr):
        return self.score_max * torch.sigmoid(self.pho(corr).squeeze(-1))

    def view_logits(self, corr, priors):
        return self.view(torch.cat([corr, priors.to(corr.dtype)], dim=-1)).squeeze(-1)


def _feature_problem(scene, device, requires_grad=False):
    """Learned-scorer problem with hand-made features: zero-mean, unit-norm local intensity
    (2 groups of 2 channels: intensity and its x-gradient) and uniform coplanarity."""
    pb = _problem(scene, device=device)

    def feats(img):
        g = img.mean(0, keepdim=True)
        g = g - torch.nn.functional.avg_pool2d(g[None], 5, 1, 2, count_include_pad=False)[0]
        gx = torch.zeros_like(g)
        gx[..., 1:] = g[..., 1:] - g[..., :-1]
        f = torch.cat([g, g, gx, gx], 0)
        f = f / f.reshape(2, 2, *f.shape[1:]).norm(dim=1).repeat_interleave(2, 0).clamp_min(1e-6)
        return f.requires_grad_(requires_grad) if requires_grad else f

    for v in [pb.ref, *pb.sources]:
        v.features = feats(v.image)
    pb.ref.coplanarity = torch.full((9, *pb.ref.hw), 1.0 / 9, device=device, requires_grad=requires_grad)
    return pb


def test_run_stage_learned_scorer_tiny_model(scene, device):
    model = TinyModel().to(device)
    opts = PatchMatchOptions(scorer="learned", scales=(1.0,), iterations_per_scale=(6,), num_selected_views=2, fused_kernel="off")
    maps = run_stage(opts, _feature_problem(scene, device), model=model)
    rel = _rel_err(maps.depth, scene[3][0])
    assert (rel < 0.05).float().mean() > 0.5, (rel < 0.05).float().mean()
    assert maps.score.min() >= 0 and maps.score.max() <= 4.0 + 0.2 * 3
    with pytest.raises(ValueError):
        run_stage(opts, _feature_problem(scene, device), model=None)


def test_learned_fused_and_plain_engine_agree(scene, device):
    """Learned scorer: the fused path (selected-view correlations) finds the plain path's planes."""
    model = TinyModel().to(device)
    for k in (8, 3):  # k = 3: the fused CPU path warps only the drawn supports (compact slots)
        base = dict(scorer="learned", scales=(1.0,), iterations_per_scale=(3,), num_selected_views=1,
                    adaptive_sampling_k=k)
        with torch.no_grad():
            plain = run_stage(PatchMatchOptions(**base, fused_kernel="off"), _feature_problem(scene, device),
                              model=model)
            fused = run_stage(PatchMatchOptions(**base, fused_kernel="on"), _feature_problem(scene, device),
                              model=model)
        same = ((fused.depth - plain.depth).abs() <= 1e-4 * plain.depth).float().mean()
        assert same > 0.97, (k, same)


def test_sample_hook_log_probs_are_differentiable(scene, device):
    model = TinyModel().to(device)
    opts = PatchMatchOptions(scorer="learned", scales=(1.0,), iterations_per_scale=(1,), num_selected_views=1, fused_kernel="off",
                             propagation="fixed", refinement="paired")
    pb = _feature_problem(scene, device, requires_grad=True)
    ctx = build_context(opts, pb, model)
    g = torch.Generator(device=device).manual_seed(0)
    d, n = init_planes(ctx, g)
    res = patchmatch_iteration(ctx, d, n, 0, g, sample=True, epsilon=0.5)
    assert res.candidate_log_prob.shape == (36, 48) and res.view_log_prob.shape == (36, 48)
    assert torch.all(res.candidate_log_prob <= 0) and torch.all(res.view_log_prob <= 1e-6)
    assert res.candidate_score.shape == (NUM_CANDIDATES, 36, 48)
    assert res.chosen.min() >= 0 and res.chosen.max() < NUM_CANDIDATES
    loss = -(res.candidate_log_prob.mean() + res.view_log_prob.mean())
    loss.backward()
    for p in (model.pho.weight, model.view.weight, pb.ref.coplanarity, pb.ref.features):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    # argmin inference picks the lowest-score candidate
    with torch.no_grad():
        res2 = patchmatch_iteration(ctx, d, n, 0, g)
    torch.testing.assert_close(res2.score, res2.candidate_score.min(0).values)
    assert res2.candidate_log_prob is None and res2.view_log_prob is None
