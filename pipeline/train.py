"""Training of patchflow's learned parts by policy gradient over PatchMatch (paper Sec. 3).

Owns one training episode (features -> coarse-to-fine PatchMatch iterations with sampled view
and candidate choices -> REINFORCE + candidate cross-entropy + coplanarity MSE), the training
options, the training-sample container and its synthetic source. Pure tensors: no file I/O
(checkpoints, data sets and the CLI live in `service/`).

The warp of a supporting pixel and the group-wise correlation follow
`pipeline.scoring.support_correlation` exactly (same validity rules, channel grouping, mean
over a group's channels); `sampled_support_correlation` only adds per-pixel supporting-pixel
subsets (adaptive sampling, paper Sec. 3.4), which the engine's fixed-offset primitive does
not need at inference. A test checks the two agree when all supports are used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from patchflow.pipeline.camera import scale_intrinsics, scaled_size
from patchflow.pipeline.evaluation import DepthMetrics
from patchflow.pipeline.geometry import MIN_Z, pixel_rays, support_depths
from patchflow.pipeline.losses import (
    candidate_cross_entropy,
    coplanarity_loss,
    coplanarity_targets,
    normals_from_depth,
    plane_likelihood,
    reinforce_loss,
)
from patchflow.pipeline.candidates import propose_candidates
from patchflow.pipeline.context import StageContext, build_context
from patchflow.pipeline.networks import NETWORK_SCALES, PatchflowModel
from patchflow.pipeline.options import FrozenModel, PatchMatchOptions
from patchflow.pipeline.patchmatch import CANDIDATE_TEMPERATURE, reconstruct_views
from patchflow.pipeline.plane_init import init_planes
from patchflow.pipeline.scoring import learned_score
from patchflow.pipeline.synthetic import make_scene, view_pairs
from patchflow.pipeline.types import SceneMeta, StageProblem, ViewTensors
from patchflow.pipeline.view_selection import select_views


class TrainOptions(FrozenModel):
    """Options of one training run (paper Sec. 4.1 where it gives a value)."""

    height: int = Field(96, ge=16, le=2048, description="Input image height, pixels.")
    width: int = Field(128, ge=16, le=2048, description="Input image width, pixels.")
    num_sources: int = Field(6, ge=1, le=16, description="Source views per sample (paper: 6).")
    best_pool: int = Field(10, ge=1, le=64, description="Best-matching views the 'best' sources are drawn from.")
    num_best: int = Field(3, ge=0, le=16, description="Sources drawn from the best pool (paper: 3); the rest random.")
    iterations: tuple[int, int, int] = Field(
        (8, 2, 1), description="PatchMatch iterations at 1/8, 1/4, 1/2 (0 = upsample only, coplanarity loss only)."
    )
    num_selected_views: int = Field(3, ge=1, le=16, description="Views kept per pixel by view selection.")
    adaptive_k: int = Field(3, ge=1, le=8, description="Supporting pixels sampled of the 8 non-centre ones (8 = all).")
    support_dilation_px: int = Field(3, ge=1, le=8, description="Dilation of the 3x3 supporting pattern.")
    gamma: float = Field(0.9, ge=0, le=1, description="Discount of future rewards.")
    epsilon_start: float = Field(0.5, ge=0, le=1, description="Initial exploration probability.")
    epsilon_min: float = Field(0.05, ge=0, le=1, description="Final exploration probability.")
    epsilon_half_life_steps: float = Field(300.0, gt=0, description="Steps over which epsilon halves.")
    sigma_depth_rel: tuple[float, float, float] = Field(
        (0.04, 0.02, 0.01), description="Reward sigma of the relative depth error per stage."
    )
    sigma_normal_deg: tuple[float, float, float] = Field(
        (25.0, 15.0, 10.0), description="Reward sigma of the normal angle per stage, degrees."
    )
    depth_perturbation: float = Field(0.25, gt=0, le=1, description="Initial inverse-depth perturbation (fraction of range).")
    normal_perturbation_deg: float = Field(30.0, gt=0, le=90, description="Initial normal perturbation, degrees.")
    perturbation_decay: float = Field(0.5, gt=0, le=1, description="Perturbation factor per iteration.")
    weight_reinforce: float = Field(1.0, ge=0, description="Weight of the REINFORCE term.")
    weight_candidate_ce: float = Field(1.0, ge=0, description="Weight of the candidate cross-entropy.")
    weight_coplanarity: float = Field(1.0, ge=0, description="Weight of the coplanarity MSE.")
    coplanarity_rel_tol: float = Field(0.01, gt=0, le=1, description="Relative depth tolerance of coplanarity targets.")
    learning_rate: float = Field(1e-3, gt=0, le=1, description="Adam learning rate.")
    grad_clip: float = Field(1.0, gt=0, description="Gradient norm clip.")
    ce_ground_truth_candidate: bool = Field(
        True,
        description="Score the ground-truth plane as an extra (never selected) candidate in the "
        "cross-entropy, so every valid pixel carries a target (a deviation from the paper for "
        "short CPU training runs).",
    )
    checkpointing: bool = Field(True, description="Gradient checkpointing of each iteration's scoring.")
    seed: int = Field(0, ge=0, description="Seed of data sampling and exploration.")

    def epsilon(self, step: int) -> float:
        """Decaying exploration probability at training step `step`."""
        e = self.epsilon_start * 0.5 ** (step / self.epsilon_half_life_steps)
        return float(max(self.epsilon_min, e))


@dataclass
class TrainSample:
    """One reference view with its sources and ground truth, at the input resolution.

    images: (V, 3, H, W) float32 RGB in [0, 1], view 0 the reference, 1.. the sources.
    K: (V, 3, 3) float32 intrinsics at (H, W), (0, 0) pixel-centre convention.
    cam_T_world: (V, 4, 4) float32 world-to-camera.
    depth: (H, W) float32 reference ground-truth depth, 0 = invalid.
    normal: (3, H, W) float32 reference ground-truth unit normals (camera frame, facing it).
    depth_range: (min, max) reference depth range, scene units.
    """

    images: Tensor
    K: Tensor
    cam_T_world: Tensor
    depth: Tensor
    normal: Tensor
    depth_range: tuple[float, float]

    def to(self, device) -> "TrainSample":
        return TrainSample(
            self.images.to(device), self.K.to(device), self.cam_T_world.to(device),
            self.depth.to(device), self.normal.to(device), self.depth_range,
        )


def choose_sources(
    ranked: list[int], num_views: int, ref: int, rng: np.random.Generator,
    num_sources: int = 6, best_pool: int = 10, num_best: int = 3,
) -> list[int]:
    """Paper's source choice: `num_best` of the `best_pool` best-ranked views, the rest drawn at
    random from the remaining views (fewer when the scene has fewer views)."""
    pool = [j for j in ranked[:best_pool] if j != ref]
    best = list(rng.choice(pool, size=min(num_best, len(pool), num_sources), replace=False)) if pool else []
    rest = [j for j in range(num_views) if j != ref and j not in best]
    k = min(num_sources - len(best), len(rest))
    rnd = list(rng.choice(rest, size=k, replace=False)) if k > 0 else []
    return [int(j) for j in best + rnd]


def sample_from_arrays(
    images: np.ndarray, K: np.ndarray, cam_T_world: np.ndarray, depth: np.ndarray,
    normal: np.ndarray | None, views: list[int], depth_range: tuple[float, float] | None = None,
) -> TrainSample:
    """TrainSample from numpy arrays of a scene (views[0] the reference).

    images: (N, H, W, 3) uint8; K: (N, 3, 3); cam_T_world: (N, 4, 4); depth: (H, W) reference
    depth (0 invalid); normal: (H, W, 3) or (3, H, W) reference normals, or None to derive
    them from the depth (`pipeline.losses.normals_from_depth`).
    """
    idx = list(views)
    img = torch.from_numpy(np.ascontiguousarray(images[idx])).permute(0, 3, 1, 2).float() / 255.0
    Kt = torch.from_numpy(np.asarray(K, np.float64)[idx]).float()
    Tt = torch.from_numpy(np.asarray(cam_T_world, np.float64)[idx]).float()
    d = torch.from_numpy(np.asarray(depth, np.float32)).clone()
    if normal is None:
        n = normals_from_depth(d, Kt[0])
        d = torch.where(n.abs().sum(0) > 0, d, torch.zeros_like(d))
    else:
        n = torch.from_numpy(np.asarray(normal, np.float32))
        if n.shape[-1] == 3 and n.shape[0] != 3:
            n = n.permute(2, 0, 1)
        n = n.contiguous().clone()
    if depth_range is None:
        v = d[d > 0]
        depth_range = (float(v.min()) * 0.9, float(v.max()) * 1.1) if v.numel() else (0.1, 10.0)
    return TrainSample(img, Kt, Tt, d, n, (float(depth_range[0]), float(depth_range[1])))


class SyntheticTrainingData:
    """Training samples drawn from patchflow's synthetic scenes (`pipeline.synthetic`).

    Scenes of `kinds` x `seeds` are rendered once (lazily) at `options.height x options.width`
    with `num_views` views. `sample(step)` is a pure function of (options.seed, step), so a
    resumed run draws exactly the samples the uninterrupted run would have drawn.
    """

    def __init__(self, options: TrainOptions, seeds: list[int], kinds: tuple[str, ...] = ("training",),
                 num_views: int = 10):
        self._make_scene = make_scene
        self._view_pairs = view_pairs
        self.options = options
        self.keys = [(k, int(s)) for s in seeds for k in kinds]
        self.num_views = num_views
        self._cache: dict = {}

    def scene(self, i: int):
        key = self.keys[i % len(self.keys)]
        if key not in self._cache:
            sc = self._make_scene(key[0], num_views=self.num_views, height=self.options.height,
                                  width=self.options.width, seed=key[1], num_surface_points=100)
            pairs, _ = self._view_pairs(sc, num_sources=self.num_views - 1)
            self._cache[key] = (sc, pairs)
        return self._cache[key]

    def sample(self, step: int, ref: int | None = None, scene_index: int | None = None) -> TrainSample:
        o = self.options
        rng = np.random.default_rng([o.seed, int(step), 17])
        si = int(rng.integers(len(self.keys))) if scene_index is None else scene_index
        sc, pairs = self.scene(si)
        r = int(rng.integers(sc.num_views)) if ref is None else ref
        ranked = [int(j) for j in pairs[r] if j >= 0]
        src = choose_sources(ranked, sc.num_views, r, rng, o.num_sources, o.best_pool, o.num_best)
        return sample_from_arrays(sc.images, sc.K, sc.cam_T_world, sc.depth[r], sc.normal[r], [r] + src,
                                  tuple(sc.depth_ranges[r]))

    def __len__(self) -> int:
        return len(self.keys)


# ---------------------------------------------------------------------------------------------
# geometry helpers of the episode


def downsample_ground_truth(depth: Tensor, normal: Tensor, K: Tensor, h: int, w: int) -> tuple[Tensor, Tensor, Tensor]:
    """Ground truth at a lower resolution (h, w), exact on planes.

    depth: (H, W), normal: (3, H, W), K: (3, 3) at (H, W). Each low-resolution pixel takes the
    plane of the nearest full-resolution pixel and intersects it with its own ray, so a plane's
    depth is exact (plain nearest sampling would be off by up to half a full-resolution pixel).
    Returns (depth (h, w), normal (3, h, w), K_s (3, 3) at (h, w)).
    """
    H, W = depth.shape
    K_s = torch.from_numpy(scale_intrinsics(K.detach().cpu().double().numpy(), w / W, h / H)).to(depth)
    v = torch.arange(h, device=depth.device, dtype=depth.dtype)
    u = torch.arange(w, device=depth.device, dtype=depth.dtype)
    vi = ((v + 0.5) * H / h - 0.5).round().clamp(0, H - 1).long()
    ui = ((u + 0.5) * W / w - 0.5).round().clamp(0, W - 1).long()
    d = depth[vi][:, ui]
    n = normal[:, vi][:, :, ui]
    rays_full = pixel_rays(K.to(depth.dtype), H, W)[:, vi][:, :, ui]
    rays_low = pixel_rays(K_s, h, w)
    num = (n * rays_full).sum(0)
    den = (n * rays_low).sum(0)
    ok = (den < -1e-6) & (d > 0)
    d_exact = torch.where(ok, d * num / torch.where(ok, den, -torch.ones_like(den)), d)
    d_exact = torch.where(d_exact > 0, d_exact, torch.zeros_like(d_exact))
    return d_exact, n, K_s


def support_offsets_3x3(dilation: int, device=None) -> Tensor:
    """(9, 2) int64 (dx, dy) offsets, row-major, centre at 4 (same order as the coplanarity)."""
    r = torch.arange(-1, 2, device=device, dtype=torch.int64) * dilation
    dy, dx = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=1)


def sample_support_indices(coplanarity: Tensor, k: int, generator: torch.Generator | None = None) -> Tensor:
    """Adaptive supporting pixels: the centre plus k of the 8 others drawn from the coplanarity.

    coplanarity: (9, H, W) in [0, 1]. Returns (k + 1, H, W) int64 indices into the 9 supports
    (centre first), drawn per pixel without replacement with probability proportional to the
    coplanarity (+1e-3 so that a pixel with no coplanar neighbour still samples). k = 8 returns
    all 9 in order.
    """
    _, h, w = coplanarity.shape
    dev = coplanarity.device
    if k >= 8:
        return torch.arange(9, device=dev)[:, None, None].expand(9, h, w).clone()
    others = torch.tensor([0, 1, 2, 3, 5, 6, 7, 8], device=dev)
    p = coplanarity.detach()[others].permute(1, 2, 0).reshape(-1, 8) + 1e-3
    pick = torch.multinomial(p, k, replacement=False, generator=generator)  # (H*W) x k
    idx = others[pick].T.reshape(k, h, w)
    return torch.cat([torch.full((1, h, w), 4, device=dev, dtype=torch.int64), idx], 0)


def sampled_support_correlation(
    ref_feat: Tensor, src_feat: Tensor, depth: Tensor, normal: Tensor, K_ref: Tensor, K_src: Tensor,
    src_T_ref: Tensor, support_idx: Tensor, weights: Tensor, groups: int, dilation: int,
) -> Tensor:
    """Group-wise correlation over per-pixel subsets of the 3x3 dilated supports.

    ref_feat (C, H, W); src_feat (S, C, Hs, Ws); depth (N, H, W); normal (N, 3, H, W);
    K_ref (3, 3); K_src (S, 3, 3); src_T_ref (S, 4, 4); support_idx (J, H, W) int64 indices into
    the 9 supports (row-major, `support_offsets_3x3(dilation)`); weights (J, H, W) weight of
    slot j at pixel p. Returns (S, N, G, H, W):
        out[s, n, g, p] = sum_j weights[j, p] * valid * mean_{c in g} ref[c, q_j(p)] *
                          bilinear(src[s, c], H_{s,n,p}(q_j(p))),  q_j(p) = p + o[support_idx[j, p]]
    with the same warp and validity as `pipeline.scoring.support_correlation` (with J = 9 and
    support_idx[j] = j the two are equal).
    """
    C, H, W = ref_feat.shape
    S, _, Hs, Ws = src_feat.shape
    N = depth.shape[0]
    dt = ref_feat.dtype
    cg = C // groups
    offs = support_offsets_3x3(dilation, ref_feat.device)
    Kinv = torch.linalg.inv(K_ref.to(dt))
    rays_p = pixel_rays(K_ref.to(dt), H, W)
    R = src_T_ref[:, :3, :3].to(dt)
    t = src_T_ref[:, :3, 3].to(dt)
    KR = K_src.to(dt) @ R
    Kt = (K_src.to(dt) @ t.unsqueeze(-1)).squeeze(-1)
    vv, uu = torch.meshgrid(torch.arange(H, device=ref_feat.device), torch.arange(W, device=ref_feat.device), indexing="ij")
    flat_ref = ref_feat.reshape(C, H * W)
    sx = 2.0 / max(Ws - 1, 1)
    sy = 2.0 / max(Hs - 1, 1)
    acc = None
    for j in range(support_idx.shape[0]):
        o = offs[support_idx[j]]  # H x W x 2
        dx, dy = o[..., 0], o[..., 1]
        qu, qv = uu + dx, vv + dy
        inside = (qu >= 0) & (qu < W) & (qv >= 0) & (qv < H)
        lin = (qv.clamp(0, H - 1) * W + qu.clamp(0, W - 1)).reshape(-1)
        ref_q = flat_ref[:, lin].reshape(C, H, W) * inside.to(dt)
        rays_q = rays_p + Kinv[:, 0, None, None] * dx.to(dt) + Kinv[:, 1, None, None] * dy.to(dt)
        d_q = support_depths(depth, normal, rays_p, rays_q)  # N x H x W
        proj = torch.einsum("sij,jhw->sihw", KR, rays_q)  # S x 3 x H x W
        x = d_q[None, :, None] * proj[:, None] + Kt[:, None, :, None, None]  # S x N x 3 x H x W
        z = x[:, :, 2]
        zc = z.clamp_min(MIN_Z)
        u = x[:, :, 0] / zc
        v = x[:, :, 1] / zc
        valid = (d_q > 0)[None] & (z > MIN_Z) & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1) & inside[None, None]
        grid = torch.stack([u * sx - 1.0, v * sy - 1.0], dim=-1).reshape(S, N * H, W, 2)
        src_q = F.grid_sample(src_feat, grid, mode="bilinear", padding_mode="border", align_corners=True)
        src_q = src_q.reshape(S, C, N, H, W)
        prod = (src_q * ref_q[None, :, None]).reshape(S, groups, cg, N, H, W).mean(2)  # S x G x N x H x W
        term = prod * (valid.to(dt) * weights[j])[:, None]
        acc = term if acc is None else acc + term
    return acc.permute(0, 2, 1, 3, 4)


# ---------------------------------------------------------------------------------------------
# one episode


def _score_candidates(
    model: PatchflowModel, ctx, support_idx: Tensor, cand_d: Tensor, cand_n: Tensor, dilation: int,
    ref_feat: Tensor, src_feat: Tensor, support: Tensor,
) -> tuple[Tensor, Tensor]:
    """Differentiable part of one iteration (checkpointed): per-view photometric scores of all
    candidates and the correlation of the current plane (candidate 0).

    support: (9, H, W) coplanarity of the reference; support_idx: (J, H, W) the supports used.
    The used weights are rescaled per pixel to the sum of all 9 weights, so the correlation
    estimates the full-pattern sum the engine computes at inference.
    Returns (pho (S, N, H, W) in [0, S_max], corr0 (S, G, H, W)).
    """
    w = support.gather(0, support_idx)
    w = w * (support.sum(0, keepdim=True) / w.sum(0, keepdim=True).clamp_min(1e-6))
    corr = sampled_support_correlation(
        ref_feat, src_feat, cand_d, cand_n, ctx.K_ref, ctx.K_src, ctx.src_T_ref, support_idx, w,
        model.num_groups, dilation,
    )
    return learned_score(model, corr), corr[:, 0]


@dataclass
class EpisodeResult:
    """Outcome of one training episode.

    loss: scalar total; parts: float values of the terms and diagnostics; depth (h, w) and
    normal (3, h, w): final estimate at the output (1/2) resolution; gt_depth (h, w) there.
    """

    loss: Tensor
    parts: dict
    depth: Tensor
    normal: Tensor
    gt_depth: Tensor


def _stage_problem(sample: TrainSample, feats, cops, s: int, h: int, w: int):
    """StageProblem of network scale s with the (differentiable) features and coplanarity."""
    V, _, H, W = sample.images.shape
    img = F.interpolate(sample.images, size=(h, w), mode="area")
    views = []
    for i in range(V):
        Ks = torch.from_numpy(scale_intrinsics(sample.K[i].detach().cpu().double().numpy(), w / W, h / H)).to(sample.K)
        views.append(ViewTensors(img[i], Ks, sample.cam_T_world[i], feats[s][i], cops[s][i] if i == 0 else None))
    return StageProblem(stage=s, ref=views[0], sources=views[1:], depth_range=sample.depth_range)


def run_episode(
    model: PatchflowModel, sample: TrainSample, options: TrainOptions, epsilon: float,
    generator: torch.Generator | None = None, greedy: bool = False,
) -> EpisodeResult:
    """One training episode on one sample: coarse-to-fine PatchMatch with sampled choices.

    Reuses the engine (`pipeline.context`, `.candidates`, `.view_selection`: context, candidate proposal, geometric priors,
    view selection, learned scoring, the same candidate set and epsilon-greedy selection), with
    the correlation computed on `options.adaptive_k` sampled supports per pixel.
    sample: at the input resolution (`TrainSample`); epsilon: probability per pixel and
    iteration that the candidate is drawn from softmax(-score) instead of the arg-min (views
    are always drawn by Gumbel top-k in training); greedy: arg-min choices, all 8 supports
    (validation). No geometric-consistency term (training has no source-view estimates; paper).
    Returns the losses and the final 1/2-resolution depth/normal.
    """
    o = options
    V, _, H, W = sample.images.shape
    pm = _episode_patchmatch_options(o, V, model)
    feats, cops = model.extract(sample.images)
    eps = 0.0 if greedy else epsilon
    k_sup = 8 if greedy else o.adaptive_k
    losses = {"reinforce": 0.0, "candidate_ce": 0.0, "coplanarity": 0.0}
    total = sample.images.new_zeros(())
    reward_last = []
    depth = normal = None
    gt_d = None
    for s, n_iter in enumerate(o.iterations):
        h, w = scaled_size(H, W, NETWORK_SCALES[s])
        gt_d, gt_n, K_s = downsample_ground_truth(sample.depth, sample.normal, sample.K[0], h, w)
        ctx = build_context(pm, _stage_problem(sample, feats, cops, s, h, w), model)
        cop = ctx.support
        tgt, val = coplanarity_targets(gt_d, gt_n, ctx.K_ref, o.support_dilation_px, o.coplanarity_rel_tol)
        l_cop = coplanarity_loss(cop, tgt, val)
        valid_gt = gt_d > 0
        depth, normal = _episode_stage_planes(ctx, depth, normal, h, w, generator)
        lps, rews, ces = [], [], []
        for it in range(n_iter):
            depth, normal, lp, reward, ce = _episode_iteration(
                model, o, ctx, s, it, depth, normal, gt_d, gt_n, k_sup, eps, greedy, generator)
            ces.append(ce)
            lps.append(lp)
            rews.append(reward)
        if n_iter == 0:  # no PatchMatch at this stage: coplanarity supervision only
            total = total + o.weight_coplanarity * l_cop
            losses["coplanarity"] += float(l_cop.detach())
            with torch.no_grad():
                r = plane_likelihood(depth, normal, gt_d, gt_n, o.sigma_depth_rel[s], o.sigma_normal_deg[s])
            reward_last.append(float(r[valid_gt].mean()) if valid_gt.any() else 0.0)
            continue
        l_rl = reinforce_loss(torch.stack(lps), torch.stack(rews), o.gamma, valid_gt)
        l_ce = torch.stack(ces).mean()
        total = total + o.weight_reinforce * l_rl + o.weight_candidate_ce * l_ce + o.weight_coplanarity * l_cop
        losses["reinforce"] += float(l_rl.detach())
        losses["candidate_ce"] += float(l_ce.detach())
        losses["coplanarity"] += float(l_cop.detach())
        reward_last.append(float(rews[-1][valid_gt].mean()) if valid_gt.any() else 0.0)
    with torch.no_grad():
        rel = ((depth - gt_d).abs() / gt_d.clamp_min(1e-12))[gt_d > 0]
        losses["reward"] = reward_last[-1]
        losses["reward_per_stage"] = reward_last
        losses["abs_rel"] = float(rel.mean()) if rel.numel() else float("nan")
        losses["within_rel_0.02"] = float((rel < 0.02).float().mean()) if rel.numel() else 0.0
    losses["loss"] = float(total.detach())
    return EpisodeResult(total, losses, depth.detach(), normal.detach(), gt_d)


def _episode_patchmatch_options(o: TrainOptions, num_views: int, model: PatchflowModel) -> PatchMatchOptions:
    """The engine options of a training episode: the learned scorer without geometric
    consistency or fused kernels, and the paper's PatchMatch-RL iteration, whatever the
    inference defaults are."""
    return PatchMatchOptions(
        scorer="learned", num_selected_views=min(o.num_selected_views, num_views - 1), geometric_consistency=False,
        support_dilation_px=o.support_dilation_px, depth_perturbation=o.depth_perturbation,
        normal_perturbation_deg=o.normal_perturbation_deg, perturbation_decay=o.perturbation_decay,
        score_max=model.score_max, fused_kernel="off",
        propagation="fixed", refinement="paired", upsampling="nearest", last_stage_search="full",
    )


def _episode_stage_planes(ctx: StageContext, depth: Tensor | None, normal: Tensor | None, h: int, w: int,
                          generator) -> tuple[Tensor, Tensor]:
    """Starting planes of an episode's stage at (h, w): random at the first stage, else the
    previous stage's nearest-upsampled (normals renormalised); no gradients."""
    with torch.no_grad():
        if depth is None:
            return init_planes(ctx, generator)
        depth = F.interpolate(depth[None, None], size=(h, w), mode="nearest")[0, 0]
        normal = F.interpolate(normal[None], size=(h, w), mode="nearest")[0]
        normal = normal / torch.linalg.vector_norm(normal, dim=0, keepdim=True).clamp_min(1e-12)
    return depth, normal


def _episode_iteration(model: PatchflowModel, o: TrainOptions, ctx: StageContext, s: int, it: int, depth: Tensor,
                       normal: Tensor, gt_d: Tensor, gt_n: Tensor, k_sup: int, eps: float, greedy: bool,
                       generator) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One sampled PatchMatch iteration `it` of stage `s` of an episode: candidates (plus the
    ground-truth plane with ce_ground_truth_candidate), their scores on k_sup sampled supports,
    view selection (Gumbel top-k), epsilon-greedy candidate choice. Returns (new depth (h, w),
    new normal (3, h, w), log-probability of the choices (h, w), reward (h, w), candidate
    cross-entropy)."""
    dev = depth.device
    valid_gt = gt_d > 0
    with torch.no_grad():
        cand_d, cand_n = propose_candidates(ctx, depth, normal, it, generator)
        n_sel = cand_d.shape[0]
        if o.ce_ground_truth_candidate:
            gd = torch.where(valid_gt, gt_d, depth)
            gn = torch.where(valid_gt[None], gt_n, normal)
            cand_d = torch.cat([cand_d, gd[None]])
            cand_n = torch.cat([cand_n, gn[None]])
        sup_idx = sample_support_indices(ctx.support, k_sup, generator)
    args = (ctx, sup_idx, cand_d, cand_n, o.support_dilation_px, ctx.ref, ctx.src, ctx.support)
    if o.checkpointing and torch.is_grad_enabled():
        pho, corr0 = checkpoint(lambda *a: _score_candidates(model, *a), *args, use_reentrant=False)
    else:
        pho, corr0 = _score_candidates(model, *args)
    # 1. pixelwise view selection (engine's policy: Gumbel top-k + Plackett-Luce log-prob)
    sel = select_views(ctx, pho[:, 0], corr0, depth, normal, sample=not greedy, generator=generator)
    # 3. candidate scores: visibility-weighted per-view log-disbelief (paper Eq. 5, no geo)
    score_all = (sel.visibility[:, None] * pho).sum(0)  # N x H x W
    score = score_all[:n_sel]
    logp = torch.log_softmax(-score / CANDIDATE_TEMPERATURE, dim=0)
    # 4. candidate selection, decaying epsilon-greedy
    with torch.no_grad():
        greedy_pick = score.argmin(0)
        gum = torch.rand(score.shape, generator=generator, device=dev).clamp(1e-12, 1 - 1e-7)
        drawn = torch.argmax(logp - torch.log(-torch.log(gum)), dim=0)
        u = torch.rand(greedy_pick.shape, generator=generator, device=dev)
        pick = torch.where(u < eps, drawn, greedy_pick)
    lp = logp.gather(0, pick[None])[0]
    if sel.log_prob is not None:
        lp = lp + sel.log_prob
    with torch.no_grad():
        depth = cand_d[:n_sel].gather(0, pick[None])[0]
        normal = cand_n[:n_sel].gather(0, pick[None, None].expand(1, 3, *pick.shape))[0]
        lik_c = plane_likelihood(cand_d, cand_n, gt_d, gt_n, o.sigma_depth_rel[s], o.sigma_normal_deg[s])
        reward = plane_likelihood(depth, normal, gt_d, gt_n, o.sigma_depth_rel[s], o.sigma_normal_deg[s])
    ce = candidate_cross_entropy(score_all / CANDIDATE_TEMPERATURE, lik_c, dim=0)
    return depth, normal, lp, reward, ce


def make_optimizer(model: PatchflowModel, options: TrainOptions) -> torch.optim.Optimizer:
    return torch.optim.Adam(model.parameters(), lr=options.learning_rate)


def step_generator(options: TrainOptions, step: int, device="cpu") -> torch.Generator:
    """Exploration RNG of training step `step`: a pure function of (seed, step), so resuming a
    run from a checkpoint repeats exactly the steps the uninterrupted run would take."""
    g = torch.Generator(device=device)
    g.manual_seed(int(options.seed) * 1_000_003 + int(step) * 7919 + 1)
    return g


def train_step(
    model: PatchflowModel, optimizer: torch.optim.Optimizer, sample: TrainSample, options: TrainOptions, step: int,
) -> dict:
    """One optimisation step on one sample. Returns the episode's float parts (+ grad_norm)."""
    model.train()
    gen = step_generator(options, step, sample.images.device)
    res = run_episode(model, sample, options, options.epsilon(step), gen)
    optimizer.zero_grad(set_to_none=True)
    res.loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), options.grad_clip)
    optimizer.step()
    parts = dict(res.parts)
    parts["grad_norm"] = float(gn)
    parts["epsilon"] = options.epsilon(step)
    return parts


@torch.no_grad()
def validate(model: PatchflowModel, samples: list[TrainSample], options: TrainOptions) -> dict:
    """Greedy episodes (arg-max choices, all 8 supports) on `samples`; pooled depth metrics at
    the output resolution (`pipeline.evaluation.DepthMetrics`) plus the mean final reward."""
    model.eval()
    acc = DepthMetrics(rel_thresholds=(0.01, 0.02, 0.05))
    rewards = []
    for i, smp in enumerate(samples):
        gen = step_generator(options, 10_000_000 + i, smp.images.device)
        res = run_episode(model, smp, options, 0.0, gen, greedy=True)
        acc.add(res.depth.cpu().numpy(), res.gt_depth.cpu().numpy())
        rewards.append(res.parts["reward"])
    out = acc.result()
    out["reward"] = float(np.mean(rewards)) if rewards else float("nan")
    return out


def checkpoint_state(model: PatchflowModel, optimizer: torch.optim.Optimizer, step: int, options: TrainOptions,
                     extra: dict | None = None) -> dict:
    """Everything needed to resume: model config + weights, optimiser state, next step, options.
    (Exploration and data sampling are pure functions of (seed, step), so no RNG state.)"""
    return {
        "config": dict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "step": int(step),
        "options": options.model_dump(mode="json"),
        "extra": dict(extra or {}),
    }


def restore_state(state: dict, device="cpu") -> tuple[PatchflowModel, torch.optim.Optimizer, int, TrainOptions]:
    """Inverse of `checkpoint_state`: (model, optimizer, next step, options)."""
    options = TrainOptions(**state["options"])
    model = PatchflowModel(**state["config"]).to(device)
    model.load_state_dict(state["state_dict"])
    opt = make_optimizer(model, options)
    opt.load_state_dict(state["optimizer"])
    return model, opt, int(state["step"]), options



def engine_depth_metrics(samples: list[TrainSample], options, model: PatchflowModel | None = None,
                         device="cpu") -> dict:
    """Depth metrics of the inference engine (`pipeline.patchmatch.reconstruct_views`) on samples.

    Each sample's reference view (index 0) is reconstructed from its sources with `options`
    (a PatchMatchOptions; scorer 'ncc' or 'learned' with `model`), and its finest-stage depth
    is compared with the ground truth brought to that resolution (`downsample_ground_truth`).
    This is the like-for-like comparison of the shipped learned scorer with ncc. Returns the
    pooled `pipeline.evaluation.DepthMetrics` result (rel thresholds 1%, 2%, 5%).
    """
    acc = DepthMetrics(rel_thresholds=(0.01, 0.02, 0.05))
    for smp in samples:
        V, _, H, W = smp.images.shape
        imgs = [(smp.images[i].permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8) for i in range(V)]
        pairs = np.full((V, V - 1), -1, np.int64)
        pairs[0] = np.arange(1, V)
        meta = SceneMeta(
            names=[f"{i:08d}.png" for i in range(V)], K=smp.K.cpu().double().numpy(),
            cam_T_world=smp.cam_T_world.cpu().double().numpy(), sizes=np.tile([H, W], (V, 1)),
            original_sizes=np.tile([H, W], (V, 1)), depth_ranges=np.tile(smp.depth_range, (V, 1)),
            pairs=pairs, pair_scores=np.zeros((V, V - 1)), ref_views=[0],
        )
        with torch.no_grad():
            maps = reconstruct_views(options, meta, imgs, model=model, views=[0], device=device)[0]
        h, w = maps.depth.shape
        gt, _, _ = downsample_ground_truth(smp.depth.cpu(), smp.normal.cpu(), smp.K[0].cpu(), h, w)
        acc.add(maps.depth.cpu().numpy(), gt.numpy())
    return acc.result()
