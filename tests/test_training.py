"""Training: coplanarity targets, losses, the sampled-support correlation, one step, resume, CLI, data."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from patchflow.pipeline.losses import (
    candidate_cross_entropy,
    coplanarity_loss,
    coplanarity_targets,
    discounted_returns,
    normals_from_depth,
    plane_likelihood,
    reinforce_loss,
)
from patchflow.pipeline.networks import PatchflowModel, model_from_file
from patchflow.pipeline.scoring import support_correlation, support_offsets
from patchflow.pipeline.synthetic import make_scene
from patchflow.pipeline.train import (
    SyntheticTrainingData,
    TrainOptions,
    checkpoint_state,
    downsample_ground_truth,
    make_optimizer,
    restore_state,
    run_episode,
    sample_from_arrays,
    sample_support_indices,
    sampled_support_correlation,
    step_generator,
    train_step,
)
from patchflow.service.errors import PatchflowInputError

TINY = dict(height=32, width=48, iterations=(2, 1, 1), num_sources=3, checkpointing=False)


def _scene_gt(kind: str, h=48, w=64):
    sc = make_scene(kind, num_views=2, height=h, width=w, seed=0, num_surface_points=10, num_sparse_points=50)
    d = torch.from_numpy(sc.depth[0])
    n = torch.from_numpy(sc.normal[0]).permute(2, 0, 1).contiguous()
    K = torch.from_numpy(sc.K[0]).float()
    return sc, d, n, K


def test_coplanarity_targets_plane_is_one():
    _, d, n, K = _scene_gt("plane")
    tgt, val = coplanarity_targets(d, n, K, dilation=3)
    assert tgt.shape == (9, 48, 64) and val.shape == (9, 48, 64)
    assert val.float().mean() > 0.8
    assert tgt[val].min() > 0.99  # every valid support lies on the one plane


def test_coplanarity_targets_zero_across_discontinuity():
    sc, d, n, K = _scene_gt("steps")
    tgt, val = coplanarity_targets(d, n, K, dilation=3)
    # support q = p + (3, 0) (index 5): depth jumps of > 10% are across a discontinuity
    dq = torch.zeros_like(d)
    dq[:, :-3] = d[:, 3:]
    jump = val[5] & ((dq - d).abs() / d.clamp_min(1e-6) > 0.1)
    assert jump.sum() > 10
    assert tgt[5][jump].max() < 0.05
    # same primitive, fronto-parallel slabs / ground: coplanar
    pid = torch.from_numpy(sc.primitive_id[0].astype(np.int64))
    pq = torch.full_like(pid, -2)
    pq[:, :-3] = pid[:, 3:]
    same_flat = val[5] & (pid == pq) & ((dq - d).abs() / d.clamp_min(1e-6) < 1e-3)
    assert same_flat.sum() > 100
    assert tgt[5][same_flat].float().mean() > 0.95
    assert torch.all(tgt[4] == 1)


def test_normals_from_depth_match_ground_truth():
    _, d, n, K = _scene_gt("plane")
    est = normals_from_depth(d, K)
    ok = est.abs().sum(0) > 0
    assert ok.float().mean() > 0.8
    cos = (est * n).sum(0)[ok]
    assert cos.min() > 0.999


def test_downsample_ground_truth_exact_on_plane():
    _, d, n, K = _scene_gt("plane")
    ds, ns, Ks = downsample_ground_truth(d, n, K, 24, 32)
    tgt, val = coplanarity_targets(ds, ns, Ks, dilation=1, rel_tol=1e-3)
    assert tgt[val].min() > 0.99  # the low-resolution depth still lies exactly on the plane


def test_losses_known_values():
    r = torch.tensor([[1.0], [0.0], [2.0]])
    R = discounted_returns(r, 0.5)
    assert torch.allclose(R[:, 0], torch.tensor([1.5, 1.0, 2.0]))
    d = torch.full((1, 2, 2), 2.0)
    n = torch.zeros(1, 3, 2, 2)
    n[:, 2] = -1
    assert torch.allclose(plane_likelihood(d, n, d[0], n[0], 0.01, 5.0), torch.ones(1, 2, 2), atol=1e-4)
    gt0 = torch.tensor([[2.0, 0.0], [2.0, 2.0]])
    assert plane_likelihood(d * 1.01, n, gt0, n[0], 0.01, 5.0)[0, 0, 1] == 0  # invalid gt
    assert abs(float(plane_likelihood(d * 1.01, n, gt0, n[0], 0.01, 5.0)[0, 0, 0]) - np.exp(-0.5)) < 1e-3
    # CE: all mass on candidate 1 -> CE = -log softmax(-s)[1]
    s = torch.tensor([[1.0], [0.0], [2.0]])[..., None]  # K x 1 x 1
    q = torch.tensor([[0.0], [1.0], [0.0]])[..., None]
    ce = candidate_cross_entropy(s, q, dim=0)
    assert abs(float(ce) + float(torch.log_softmax(-s, 0)[1])) < 1e-6
    # REINFORCE gradient raises the log-prob of the action with the above-baseline return
    lp = torch.zeros(1, 2, requires_grad=True)
    loss = reinforce_loss(lp, torch.tensor([[1.0, 0.0]]), 0.9)
    loss.backward()
    assert lp.grad[0, 0] < 0 < lp.grad[0, 1]


def test_coplanarity_loss_is_masked_mse_and_leaves_targets_alone():
    pred = torch.zeros(1, 9, 2, 2, requires_grad=True)
    target = torch.ones(1, 9, 2, 2, requires_grad=True)
    valid = torch.zeros(1, 9, 2, 2, dtype=torch.bool)
    valid[0, 0, 0, 0] = valid[0, 4, 1, 1] = True
    with torch.no_grad():
        target[0, 4, 1, 1] = 0.5
    loss = coplanarity_loss(pred, target, valid)
    assert abs(float(loss) - (1.0 + 0.25) / 2) < 1e-6  # mean over the 2 valid entries only
    loss.backward()
    assert target.grad is None  # targets are detached
    assert float(pred.grad[0, 0, 0, 0]) == pytest.approx(-1.0) and float(pred.grad[0, 4, 1, 1]) == pytest.approx(-0.5)
    assert int((pred.grad != 0).sum()) == 2
    assert float(coplanarity_loss(pred, target, torch.zeros_like(valid))) == 0.0  # nothing valid: 0, not NaN


def test_sampled_correlation_matches_engine_with_all_supports():
    g = torch.Generator().manual_seed(0)
    C, H, W, S, N = 8, 10, 12, 2, 3
    ref = torch.randn(C, H, W, generator=g)
    src = torch.randn(S, C, H, W, generator=g)
    depth = 2 + torch.rand(N, H, W, generator=g)
    normal = torch.zeros(N, 3, H, W)
    normal[:, 2] = -1
    normal[:, 0] = 0.2 * torch.randn(N, H, W, generator=g)
    normal = normal / normal.norm(dim=1, keepdim=True)
    K = torch.tensor([[10.0, 0, 5.5], [0, 10.0, 4.5], [0, 0, 1]])
    Ks = K[None].expand(S, 3, 3).clone()
    T = torch.eye(4).repeat(S, 1, 1)
    T[0, 0, 3] = -0.2
    T[1, 1, 3] = 0.15
    w = torch.rand(9, H, W, generator=g)
    want = support_correlation(ref, src, depth, normal, K, Ks, T, support_offsets(2), w, 2)
    idx = torch.arange(9)[:, None, None].expand(9, H, W)
    got = sampled_support_correlation(ref, src, depth, normal, K, Ks, T, idx, w, 2, 2)
    assert got.shape == (S, N, 2, H, W)
    assert torch.allclose(got, want, atol=1e-5)
    # a random per-pixel subset equals the full pattern with the other weights zeroed
    sub = sample_support_indices(w, 3, g)
    mask = torch.zeros(9, H, W).scatter(0, sub, 1.0)
    want_sub = support_correlation(ref, src, depth, normal, K, Ks, T, support_offsets(2), w * mask, 2)
    got_sub = sampled_support_correlation(ref, src, depth, normal, K, Ks, T, sub, w.gather(0, sub), 2, 2)
    assert torch.allclose(got_sub, want_sub, atol=1e-5)


def test_sample_support_indices_follow_coplanarity():
    g = torch.Generator().manual_seed(0)
    w = torch.zeros(9, 4, 5)
    w[[1, 3, 5, 7]] = 1.0  # only the 4-neighbours are coplanar
    idx = sample_support_indices(w, 3, g)
    assert idx.shape == (4, 4, 5)
    assert torch.all(idx[0] == 4)
    assert torch.isin(idx[1:], torch.tensor([1, 3, 5, 7])).float().mean() > 0.97
    srt = idx.sort(0).values
    assert torch.all(srt[1:] != srt[:-1])  # distinct per pixel
    assert sample_support_indices(w, 8).shape == (9, 4, 5)


@pytest.fixture(scope="module")
def tiny_data():
    opts = TrainOptions(**TINY)
    return opts, SyntheticTrainingData(opts, seeds=[0, 1])


def test_one_step_lowers_loss_on_fixed_batch(tiny_data):
    """One Adam step on a fixed batch lowers its loss. One greedy iteration at the coarsest
    stage from a fixed initialisation keeps the candidates fixed, so the loss (candidate CE +
    coplanarity at all scales + REINFORCE) is a deterministic function of the weights."""
    opts, data = tiny_data
    opts = opts.model_copy(update={"learning_rate": 1e-3, "iterations": (1, 0, 0)})
    torch.manual_seed(0)
    model = PatchflowModel()
    opt = make_optimizer(model, opts)
    sample = data.sample(0)

    def loss():
        return run_episode(model, sample, opts, 0.0, step_generator(opts, 0), greedy=True)

    before = loss()
    opt.zero_grad()
    before.loss.backward()
    opt.step()
    with torch.no_grad():
        after = loss()
    assert float(after.loss) < float(before.loss.detach())
    assert np.isfinite(before.parts["abs_rel"])


def test_checkpoint_resume_gives_identical_next_steps(tiny_data, tmp_path):
    opts, data = tiny_data
    torch.manual_seed(0)
    model = PatchflowModel()
    opt = make_optimizer(model, opts)
    train_step(model, opt, data.sample(0), opts, 0)
    path = tmp_path / "ckpt.pt"
    torch.save(checkpoint_state(model, opt, 1, opts), path)
    parts_a = [train_step(model, opt, data.sample(s), opts, s) for s in (1, 2)]
    m2, o2, step, opts2 = restore_state(torch.load(path, weights_only=True))
    assert step == 1 and opts2 == opts
    parts_b = [train_step(m2, o2, data.sample(s), opts2, s) for s in (1, 2)]
    for a, b in zip(parts_a, parts_b):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5, abs=1e-6)
    for k, v in model.state_dict().items():
        assert torch.allclose(v, m2.state_dict()[k], atol=1e-6), k


def test_train_command_resumes_and_writes_weights(tmp_path):
    from patchflow.service.cli import main

    out = tmp_path / "run"
    common = ["train", "--out", str(out), "--height", "32", "--width", "48", "--iterations", "1,1,1",
              "--train-seeds", "0-1", "--val-seeds", "50", "--val-samples", "1", "--checkpoint-every", "1"]
    assert main(common + ["--steps", "1"]) == 0
    assert main(common + ["--steps", "2"]) == 0
    lines = (out / "log.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2]
    m = model_from_file(out / "weights.pt")
    blob = torch.load(out / "weights.pt", weights_only=True)
    assert blob["meta"]["steps"] == 2 and blob["meta"]["validation"]["step"] == 2
    assert isinstance(m, PatchflowModel)
    assert main(common + ["--steps", "2"]) == 0  # resumed at step 2: nothing left to do
    assert len((out / "log.jsonl").read_text().splitlines()) == 2
    assert main(["train", "--out", str(tmp_path / "x"), "--train-seeds", "0-3", "--val-seeds", "3"]) == 2
    assert main(["train", "--out", str(tmp_path / "x"), "--iterations", "8,2"]) == 2


def _write_blendedmvs(scene_root, out):
    """Re-layout a patchflow MVSNet scene with BlendedMVS folder names (jpg images, pfm depths)."""
    (out / "cams").mkdir(parents=True)
    for p in (scene_root / "cams").iterdir():
        shutil.copy(p, out / "cams" / p.name)
    shutil.copy(scene_root / "pair.txt", out / "pair.txt")
    (out / "blended_images").mkdir()
    (out / "rendered_depth_maps").mkdir()
    for p in sorted((scene_root / "images").iterdir()):
        img = cv2.imread(str(p))
        cv2.imwrite(str(out / "blended_images" / (p.stem + ".jpg")), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(out / "blended_images" / (p.stem + "_masked.jpg")), img * 0)
    for p in sorted((scene_root / "depths").iterdir()):
        shutil.copy(p, out / "rendered_depth_maps" / p.name)


def test_mvsnet_training_set(tmp_path):
    from patchflow.service.learning.datasets import MvsnetTrainingSet
    from patchflow.service.scenes.demo import write_mvsnet_scene

    sc = make_scene("training", num_views=5, height=48, width=64, seed=3, num_surface_points=10,
                    num_sparse_points=300)
    plain = write_mvsnet_scene(sc, tmp_path / "plain")
    bmvs_root = tmp_path / "bmvs"
    _write_blendedmvs(plain, bmvs_root / "5a3ca9cb")
    opts = TrainOptions(height=24, width=32, num_sources=3)
    for root in (plain, bmvs_root):
        ds = MvsnetTrainingSet(root, opts)
        smp = ds.sample(0)
        assert smp.images.shape == (4, 3, 24, 32)
        assert smp.depth.shape == (24, 32) and smp.normal.shape == (3, 24, 32)
        assert 0 <= smp.images.min() and smp.images.max() <= 1
        assert torch.allclose(smp.K[0, 0, 0], torch.tensor(sc.K[0, 0, 0] * 0.5, dtype=torch.float32))
        assert (smp.depth > 0).float().mean() > 0.5
        ok = smp.normal.abs().sum(0) > 0
        assert torch.all(smp.depth[~ok] == 0)
        # same sample for the same step (resumable), different for another
        assert torch.equal(ds.sample(0).images, smp.images)
    # bad input names the file
    (bmvs_root / "5a3ca9cb" / "rendered_depth_maps" / "00000002.pfm").unlink()
    with pytest.raises(PatchflowInputError, match="00000002.pfm"):
        MvsnetTrainingSet(bmvs_root, opts)
    (tmp_path / "empty" / "scan1").mkdir(parents=True)
    with pytest.raises(PatchflowInputError, match="cams"):
        MvsnetTrainingSet(tmp_path / "empty", opts)
    with pytest.raises(PatchflowInputError, match="does not exist"):
        MvsnetTrainingSet(tmp_path / "missing", opts)


def test_sample_from_arrays_derives_normals():
    sc = make_scene("plane", num_views=3, height=32, width=48, seed=0, num_surface_points=10, num_sparse_points=50)
    smp = sample_from_arrays(sc.images, sc.K, sc.cam_T_world, sc.depth[0], None, [0, 1, 2])
    gt = torch.from_numpy(sc.normal[0]).permute(2, 0, 1)
    ok = smp.normal.abs().sum(0) > 0
    assert ok.float().mean() > 0.7
    assert ((smp.normal * gt).sum(0)[ok]).min() > 0.999
