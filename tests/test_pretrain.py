"""Supervised pre-training and its real training data: the hololens RGB-D loader with the
evaluation-frame exclusion, the sensor-to-SfM depth scale, the pixel-list correlation and one
pre-training step."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from patchflow.pipeline.networks import PatchflowModel
from patchflow.pipeline.pretrain import (
    PretrainOptions,
    from_train_sample,
    pixel_support_correlation,
    pretrain_loss,
    pretrain_step,
    random_crop,
)
from patchflow.pipeline.train import SyntheticTrainingData, TrainOptions, make_optimizer, sampled_support_correlation
from patchflow.service.learning.datasets import EVAL_FRAMES, RgbdSequenceSet, frame_exclusion
from tests.conftest import require_scene


@pytest.fixture(scope="module")
def hololens(shared_data):
    return require_scene(shared_data, "hololens_000_dev")


def test_exclusion_list_covers_eval_frames_and_neighbours():
    ex = frame_exclusion()
    assert len(ex) == 9 * 9
    for f in EVAL_FRAMES:
        assert all(f + d in ex for d in range(-4, 5))
    assert 14 not in ex and 24 not in ex


def test_rgbd_loader_never_uses_excluded_frames(hololens):
    ex = frame_exclusion()
    ds = RgbdSequenceSet(hololens, exclude=ex, num_sources=6)
    nums = lambda names: {int(n[:5]) for n in names}  # noqa: E731
    used = set()
    for ref, srcs in ds.plan:
        views = nums([ds.names[ref]] + [ds.names[j] for j in srcs])
        assert not views & ex, f"sample {ds.names[ref]} uses excluded frames {sorted(views & ex)}"
        used |= views
    # every allowed frame with a scale is a reference; sampled steps obey the list too
    assert len(ds) >= 100
    for step in range(40):
        s = ds.sample_views(step)
        assert not nums([ds.names[v] for v in [s[0], *s[1]]]) & ex
    smp = ds.sample(3)
    assert not nums(smp.names) & ex
    assert smp.src_images.shape[0] == len(smp.names) - 1
    # without the list the same loader does use those frames (the check above can fail)
    ds_all = RgbdSequenceSet(hololens, exclude=(), num_sources=6)
    used_all = set()
    for ref, srcs in ds_all.plan:
        used_all |= nums([ds_all.names[ref]] + [ds_all.names[j] for j in srcs])
    assert used_all & ex
    # sources follow inference's view ranking (best first) with excluded views dropped
    ref, srcs = ds.plan[0]
    ranked = [j for j in ds.meta.sources(ref) if not ds.excluded[j]]
    assert srcs == ranked[: len(srcs)]


def test_rgbd_depth_is_rescaled_to_the_sparse_points(hololens):
    ds = RgbdSequenceSet(hololens, exclude=frame_exclusion())
    assert 0.9 < ds.scale.min() and ds.scale.max() < 1.1
    assert np.ptp(ds.scale) > 0.02  # the scale differs per frame
    ds_raw = RgbdSequenceSet(hololens, exclude=frame_exclusion(), rescale_to_sfm=False)
    v = int(np.argmax(np.abs(ds.scale - 1)))
    a, b = ds.depth(v), ds_raw.depth(v)
    m = b > 0
    np.testing.assert_allclose(a[m] / b[m], ds.scale[v], rtol=1e-5)
    # the samples carry the loader's label precision (off by default)
    assert ds.sample(0).depth_sigma_floor == 0.0
    soft = RgbdSequenceSet(hololens, exclude=frame_exclusion(), label_sigma_rel=0.03)
    assert soft.sample(0).depth_sigma_floor == 0.03


def test_depth_sigma_floor_softens_the_candidate_targets():
    """A sample's depth_sigma_floor replaces sharper per-scale sigmas in the likelihood (so the
    loss changes), and a floor below every sigma changes nothing."""
    o = TrainOptions(height=64, width=80, num_sources=3)
    crop = random_crop(from_train_sample(SyntheticTrainingData(o, [0]).sample(0)), 48, 64, np.random.default_rng(0))
    po = PretrainOptions(crop_height=48, crop_width=64, pixels_per_scale=128)
    torch.manual_seed(0)
    model = PatchflowModel()
    ce = {}
    for floor in (0.0, 0.001, 0.08):
        g = torch.Generator()
        g.manual_seed(5)
        with torch.no_grad():
            _, parts = pretrain_loss(model, dataclasses.replace(crop, depth_sigma_floor=floor), po, g)
        ce[floor] = parts["candidate_ce"]
    assert ce[0.001] == pytest.approx(ce[0.0], rel=1e-6)
    assert abs(ce[0.08] - ce[0.0]) > 1e-3


def test_pixel_correlation_matches_map_correlation():
    torch.manual_seed(0)
    C, H, W, S, N = 16, 20, 24, 2, 3
    ref = torch.randn(C, H, W)
    src = torch.randn(S, C, 22, 26)
    K = torch.tensor([[20.0, 0, 12], [0, 20, 10], [0, 0, 1]])
    Ks = torch.tensor([[21.0, 0, 13], [0, 21, 11], [0, 0, 1]]).expand(S, 3, 3)
    T = torch.eye(4).repeat(S, 1, 1)
    T[0, 0, 3] = 0.1
    T[1, 1, 3] = -0.1
    d = 2 + torch.rand(N, H, W)
    n = torch.randn(N, 3, H, W)
    n[:, 2] = -3
    n = n / n.norm(dim=1, keepdim=True)
    w = torch.rand(9, H, W)
    full = sampled_support_correlation(ref, src, d, n, K, Ks, T, torch.arange(9)[:, None, None].expand(9, H, W), w, 4, 3)
    u = torch.tensor([0, 5, 23, 10])
    v = torch.tensor([0, 7, 19, 3])
    px = pixel_support_correlation(ref, src, u, v, d[:, v, u][:, None], n[:, :, v, u][:, :, None], K, Ks, T,
                                   w[:, v, u], 4, 3)
    torch.testing.assert_close(px, full[:, :, :, v, u].permute(0, 1, 3, 2), atol=1e-5, rtol=1e-5)


def test_pretrain_steps_lower_the_loss_on_a_fixed_sample():
    torch.manual_seed(0)
    o = TrainOptions(height=64, width=80, num_sources=3)
    smp = from_train_sample(SyntheticTrainingData(o, [0]).sample(0))
    po = PretrainOptions(crop_height=48, crop_width=64, pixels_per_scale=128, learning_rate=3e-3)
    crop = random_crop(smp, 48, 64, np.random.default_rng(0))
    assert crop.ref_image.shape[-2:] == (48, 64) and crop.src_images.shape[-2:] == (64, 80)
    model = PatchflowModel()
    opt = make_optimizer(model, o.model_copy(update={"learning_rate": 3e-3}))
    g = torch.Generator()
    g.manual_seed(1)
    before, parts = pretrain_loss(model, crop, po, g)
    assert parts["pixels"] > 0 and np.isfinite(parts["loss"])
    for step in range(6):
        pretrain_step(model, opt, crop, po, step)
    g = torch.Generator()
    g.manual_seed(1)
    after, _ = pretrain_loss(model, crop, po, g)
    assert float(after) < float(before)


def test_source_gradients_option_only_changes_the_backward_pass():
    """Off (default), the sources' features are a stop-gradient target: the same loss, no
    gradient through the source images, but the shared feature network still gets one (through
    the reference); on, the gradient also flows through the sources."""
    o = TrainOptions(height=64, width=80, num_sources=3)
    smp = from_train_sample(SyntheticTrainingData(o, [0]).sample(0))
    crop = random_crop(smp, 48, 64, np.random.default_rng(0))
    torch.manual_seed(0)
    model = PatchflowModel()
    out = {}
    for flag in (False, True):
        po = PretrainOptions(crop_height=48, crop_width=64, pixels_per_scale=128, source_gradients=flag)
        src = crop.src_images.clone().requires_grad_(True)
        ref = crop.ref_image.clone().requires_grad_(True)
        sample = dataclasses.replace(crop, src_images=src, ref_image=ref)
        model.zero_grad(set_to_none=True)
        g = torch.Generator()
        g.manual_seed(3)
        loss, _ = pretrain_loss(model, sample, po, g)
        loss.backward()
        feat_grad = sum(float(p.grad.abs().sum()) for p in model.features.parameters() if p.grad is not None)
        out[flag] = (float(loss), src.grad, float(ref.grad.abs().sum()), feat_grad)
    assert out[False][0] == pytest.approx(out[True][0], rel=1e-6)
    assert out[False][1] is None
    assert out[True][1] is not None and float(out[True][1].abs().sum()) > 0
    assert out[False][2] > 0 and out[False][3] > 0
    assert out[True][3] != pytest.approx(out[False][3], rel=1e-3)


def test_train_command_pretrains_resumes_then_reinforces(tmp_path):
    from patchflow.service.cli import main

    out = tmp_path / "run"
    common = ["train", "--out", str(out), "--crop", "32x48", "--height", "32", "--width", "48",
              "--iterations", "1,1,1", "--train-seeds", "0", "--val-seeds", "1000", "--val-samples", "1",
              "--pretrain-pixels", "64", "--pretrain-sources", "2", "--threads", "1", "--no-grad-checkpointing"]
    assert main(common + ["--pretrain-steps", "2", "--steps", "0"]) == 0
    assert (out / "pretrain_weights.pt").is_file()
    st = torch.load(out / "pretrain_checkpoint.pt", weights_only=True)
    assert st["step"] == 2
    # resume the supervised stage to 3 steps, then one REINFORCE step from its weights
    assert main(common + ["--pretrain-steps", "3", "--steps", "1"]) == 0
    lines = (out / "pretrain_log.jsonl").read_text().splitlines()
    assert [__import__("json").loads(x)["step"] for x in lines] == [1, 2, 3]
    assert (out / "weights.pt").is_file() and (out / "log.jsonl").read_text().count("\n") == 1
    assert main(["train", "--out", str(tmp_path / "bad"), "--pretrain-steps", "1", "--steps", "0",
                 "--pretrain-data", "mesh:/x"]) == 2
