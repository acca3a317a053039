"""One parity suite over every scorer implementation this machine has (`pipeline/scorers.py`).

Every test taking `impl` runs once per implementation available for the `--device` of
tests/conftest.py: 'plain' always, 'fused-cpu' (the C++/OpenMP extension, JIT-built once per
machine) on cpu, 'fused-cuda' (Triton) on cuda or, with TRITON_INTERPRET=1 and triton
installed, interpreted on cpu tensors. Each implementation is built by `make_scorer` (the way the
engine gets it) and compared with the plain float64 functions of `pipeline.scoring` /
`pipeline.geometry`: on cpu the float64 cases must match to 1e-9 (same masks exactly); float32
cases (and Triton, which computes in float32) may differ where float rounding moves a sample
across an image border or a variance across NCC_MIN_VAR, so they check that all but a tiny
fraction of outputs agree to ~1e-4 relative.
"""
from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from patchflow.pipeline import kernels, scoring
from patchflow.pipeline.checks import check_shape
from patchflow.pipeline.geometry import NCC_INVALID, reprojection_error
from patchflow.pipeline.options import PatchMatchOptions
from patchflow.pipeline.scorers import (
    PhotometricInputs,
    Planes,
    SourceDepths,
    Support,
    WarpGeometry,
    make_scorer,
)

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# implementations on this machine


def available_implementations(device: str) -> list[str]:
    """'plain' plus the fused flavour that runs on `device` here."""
    out = ["plain"]
    dt = torch.device(device).type
    if dt == "cpu" and kernels.unavailable_reason("cpu") is None:
        out.append("fused-cpu")
    interpreted = dt == "cpu" and os.environ.get("TRITON_INTERPRET") == "1"
    if (dt == "cuda" or interpreted) and kernels.unavailable_reason("cuda") is None:
        out.append("fused-cuda")
    return out


def pytest_generate_tests(metafunc):
    if "impl" in metafunc.fixturenames:
        metafunc.parametrize("impl", available_implementations(metafunc.config.getoption("--device")))


def scorer_for(impl: str, kind: str, inputs, needs_grad: bool = False):
    """The `impl` scorer of `kind`, built by make_scorer as the engine builds it."""
    mode = "off" if impl == "plain" else "on"
    device = {"plain": inputs_device(inputs), "fused-cpu": "cpu", "fused-cuda": "cuda"}[impl]
    s = make_scorer(PatchMatchOptions(fused_kernel=mode), device, needs_grad, inputs, kind=kind)
    if not needs_grad:
        assert s.implementation == impl, (s.implementation, s.reason)
    return s


def inputs_device(inputs):
    return inputs.geometry.K_ref.device


def tolerance(impl: str, dtype=torch.float64, kind: str = "") -> tuple[float, float]:
    """(rtol, bad fraction) against the float64 plain reference. The fused NCC accumulates its
    moments of intensities shifted by the pixel's own (CUDA: in float64), so its variance does
    not cancel; the plain float32 NCC has the single-pass variance's cancellation error."""
    if dtype == torch.float64 and impl != "fused-cuda":
        return 1e-9, 0.0
    if dtype == torch.float32 and impl == "plain" and kind == "ncc":
        return 1e-3, 2e-2
    return 1e-4, 2e-3


# ---------------------------------------------------------------------------------------------
# problem generator (also used by tests/test_kernels.py)


def _rot(axis_angle: torch.Tensor) -> torch.Tensor:
    a = axis_angle
    k = torch.zeros(3, 3, dtype=a.dtype)
    k[0, 1], k[0, 2], k[1, 2] = -a[2], a[1], -a[0]
    k = k - k.T
    return torch.linalg.matrix_exp(k)


def make_problem(
    seed: int,
    S: int = 2,
    N: int = 3,
    C: int = 8,
    G: int = 2,
    H: int = 12,
    W: int = 16,
    dilation: int = 2,
    baseline: float = 0.3,
    rot: float = 0.1,
    facing: bool = True,
    src_hw: tuple[int, int] | None = None,
    dtype=torch.float64,
):
    """Random plane-sweep problem: dict of the primitives' keyword arguments (cpu tensors)."""
    g = torch.Generator().manual_seed(seed)
    hs, ws = src_hw or (H, W)
    f = 0.9 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f * 1.05, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    fs = 0.9 * ws
    K_src = torch.tensor([[fs, 0.0, (ws - 1) / 2], [0.0, fs, (hs - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    K_src = K_src.expand(S, 3, 3).clone()
    K_src[:, 0, 2] += torch.randn(S, generator=g, dtype=dtype)
    T = torch.eye(4, dtype=dtype).repeat(S, 1, 1)
    for s in range(S):
        T[s, :3, :3] = _rot(torch.randn(3, generator=g, dtype=dtype) * rot)
        T[s, :3, 3] = torch.randn(3, generator=g, dtype=dtype) * baseline
    depth = 1.5 + 2.5 * torch.rand(N, H, W, generator=g, dtype=dtype)
    nrm = torch.randn(N, 3, H, W, generator=g, dtype=dtype)
    if facing:
        nrm[:, 2] = -nrm[:, 2].abs() - 0.8
    nrm = nrm / nrm.norm(dim=1, keepdim=True)
    offsets = scoring.support_offsets(dilation)
    Q = offsets.shape[0]
    weights = torch.rand(Q, H, W, generator=g, dtype=dtype)
    ref_feat = torch.randn(C, H, W, generator=g, dtype=dtype)
    src_feat = torch.randn(S, C, hs, ws, generator=g, dtype=dtype)
    ref_img = torch.rand(1, H, W, generator=g, dtype=dtype)
    src_img = torch.rand(S, 1, hs, ws, generator=g, dtype=dtype)
    return dict(
        ref_feat=ref_feat, src_feat=src_feat, ref_img=ref_img, src_img=src_img, depth=depth,
        normal=nrm, K_ref=K, K_src=K_src, src_T_ref=T, offsets=offsets, weights=weights, groups=G,
    )


def corr_args(p, device):
    """Positional arguments of `scoring.support_correlation` (and its kernels)."""
    keys = ["ref_feat", "src_feat", "depth", "normal", "K_ref", "K_src", "src_T_ref", "offsets", "weights"]
    return [p[k].to(device) for k in keys] + [p["groups"]]


def ncc_args(p, device):
    """Positional arguments of `scoring.support_ncc` (and its kernels)."""
    keys = ["ref_img", "src_img", "depth", "normal", "K_ref", "K_src", "src_T_ref", "offsets", "weights"]
    return [p[k].to(device) for k in keys]


def to_dtype(args, dtype):
    return [a.to(dtype) if torch.is_tensor(a) and a.is_floating_point() else a for a in args]


def assert_mostly_close(got, want, rtol, max_bad_fraction, label=""):
    """All elements within rtol * max|want| (+ tiny abs), except at most max_bad_fraction."""
    assert got.shape == want.shape, (got.shape, want.shape)
    got = got.detach().double().cpu()
    want = want.detach().double().cpu()
    assert torch.isfinite(got).all(), f"{label}: non-finite output"
    scale = max(float(want.abs().max()), 1e-6)
    bad = (got - want).abs() > rtol * scale + 1e-7
    frac = float(bad.double().mean())
    worst = float((got - want).abs().max())
    assert frac <= max_bad_fraction, f"{label}: {frac:.2e} of outputs differ (worst {worst:.3g}, scale {scale:.3g})"


def scoring_inputs(p, device, kind: str):
    """(PhotometricInputs, Planes, Support) of problem p for the correlation or ncc scorer."""
    geo = WarpGeometry(p["K_ref"].to(device), p["K_src"].to(device), p["src_T_ref"].to(device))
    if kind == "correlation":
        inputs = PhotometricInputs(p["ref_feat"].to(device), p["src_feat"].to(device), geo, p["groups"])
    else:
        inputs = PhotometricInputs(p["ref_img"].to(device), p["src_img"].to(device), geo)
    planes = Planes(p["depth"].to(device), p["normal"].to(device))
    return inputs, planes, Support(p["offsets"].to(device), p["weights"].to(device))


def reference(p, kind: str):
    """The plain float64 full result of problem p (cpu)."""
    args = corr_args(p, "cpu") if kind == "correlation" else ncc_args(p, "cpu")
    fn = scoring.support_correlation if kind == "correlation" else scoring.support_ncc
    return fn(*to_dtype(args, torch.float64))


def random_views(S: int, k: int, hw: tuple[int, int], seed: int, device) -> torch.Tensor:
    """(k, H, W) int64 distinct per-pixel source indices."""
    g = torch.Generator().manual_seed(seed)
    h, w = hw
    return torch.stack([torch.randperm(S, generator=g)[:k] for _ in range(h * w)], -1).reshape(k, h, w).to(device)


# ---------------------------------------------------------------------------------------------
# full results over random cases

CASES = [
    # id, make_problem kwargs
    ("small", dict(S=1, N=1, C=4, G=1)),
    ("groups", dict(S=2, N=3, C=12, G=3)),
    ("many_groups", dict(S=3, N=2, C=16, G=16, dilation=1)),
    ("wide_baseline_borders", dict(S=2, N=4, C=8, G=4, baseline=1.5, rot=0.3)),
    ("any_normals", dict(S=2, N=3, C=8, G=2, facing=False)),
    ("src_size", dict(S=2, N=2, C=6, G=2, src_hw=(9, 21), H=11, W=13)),
    ("dilation3", dict(S=1, N=5, C=8, G=2, dilation=3, H=14, W=18)),
]


@pytest.mark.parametrize("case", [c[1] for c in CASES], ids=[c[0] for c in CASES])
@pytest.mark.parametrize("seed", [0, 1])
def test_correlation_full_float64(impl, device, case, seed):
    p = make_problem(seed, **case)
    inputs, planes, support = scoring_inputs(p, device, "correlation")
    got = scorer_for(impl, "correlation", inputs).full(planes, support)
    want = reference(p, "correlation")
    assert got.shape == (case["S"], case["N"], case["G"], *p["depth"].shape[1:])
    assert_mostly_close(got, want, *tolerance(impl), "correlation f64")
    assert float(want.abs().max()) > 0  # the case exercises something


@pytest.mark.parametrize("case", [c[1] for c in CASES], ids=[c[0] for c in CASES])
@pytest.mark.parametrize("seed", [0, 1])
def test_ncc_full_float64(impl, device, case, seed):
    p = make_problem(seed + 10, **case)
    inputs, planes, support = scoring_inputs(p, device, "ncc")
    got = scorer_for(impl, "ncc", inputs).full(planes, support)
    want = reference(p, "ncc")
    assert got.shape == (case["S"], case["N"], *p["depth"].shape[1:])
    assert_mostly_close(got, want, *tolerance(impl), "ncc f64")
    assert bool((want > NCC_INVALID).any())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_close_to_float64(impl, device, seed):
    """float32 inputs: within rounding of the float64 plain path (the fused NCC accumulates
    shifted moments (CUDA: float64 ones), so it is close to float64 and to float32 plain up to
    that path's own cancellation error)."""
    p = make_problem(seed + 20, S=3, N=4, C=16, G=4, H=16, W=20, baseline=0.6, dtype=torch.float32)
    for kind in ("correlation", "ncc"):
        inputs, planes, support = scoring_inputs(p, device, kind)
        got = scorer_for(impl, kind, inputs).full(planes, support)
        assert got.dtype == torch.float32
        assert_mostly_close(got, reference(p, kind), *tolerance(impl, torch.float32, kind), f"{kind} f32 vs f64 plain")
        plain32 = scorer_for("plain", kind, inputs).full(planes, support)
        rtol, frac = (1e-4, 2e-3) if kind == "correlation" else (1e-3, 2e-2)
        assert_mostly_close(got, plain32, rtol, frac, f"{kind} f32 vs f32 plain")


# ---------------------------------------------------------------------------------------------
# selected views, compact supports, gradients


@pytest.mark.parametrize("kind", ["correlation", "ncc"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_selected_equals_full_gathered(impl, device, kind, dtype):
    """Against per-pixel selected sources = the full (S, N, ...) result gathered there."""
    p = make_problem(30, S=4, N=5, C=16, G=4, H=14, W=18, dtype=dtype)
    inputs, planes, support = scoring_inputs(p, device, kind)
    scorer = scorer_for(impl, kind, inputs)
    view = random_views(4, 3, (14, 18), 3, device)
    got = scorer.selected(planes, support, view)
    want_full = reference(p, kind)
    idx = view.cpu().reshape(3, *([1] * (want_full.dim() - 3)), 14, 18).expand(3, *want_full.shape[1:])
    want = want_full.gather(0, idx)
    # the Triton kernels compute and return float32 whatever the input dtype
    assert got.shape == want.shape and got.dtype == (torch.float32 if impl == "fused-cuda" else dtype)
    assert_mostly_close(got, want, *tolerance(impl, dtype, kind), f"{kind} selected")
    # the same view twice gives the same rows
    twice = scorer.selected(planes, support, view[:1].expand(2, -1, -1).contiguous())
    assert torch.equal(twice[0], twice[1])


@pytest.mark.parametrize("kind", ["correlation", "ncc"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compact_support_equals_dense(impl, device, kind, dtype):
    """Adaptive sampling as compact slots (the fused CPU kernels warp only the drawn samples) =
    the dense weights with zeros elsewhere, for the full and the selected-view results."""
    p = make_problem(31, S=3, N=4, C=8, G=2, H=14, W=18, dtype=dtype)
    inputs, planes, support = scoring_inputs(p, device, kind)
    w = support.weights
    slots, wc = scoring.adaptive_support_slots(w.cpu(), 3, torch.Generator().manual_seed(5))
    assert slots.shape == (4, 14, 18) and torch.all(slots[0] == 4)  # centre first (infinite key)
    torch.testing.assert_close(wc.sum(0), w.cpu().sum(0))
    compact = Support(support.offsets, wc.to(device), slots=slots.to(device))
    dense = compact.dense_weights
    assert dense.shape == w.shape and torch.all((dense > 0).sum(0) == 4)
    p_dense = dict(p, weights=dense.cpu())
    want = reference(p_dense, kind)
    scorer = scorer_for(impl, kind, inputs)
    rtol, frac = tolerance(impl, dtype, kind)
    assert_mostly_close(scorer.full(planes, compact), want, rtol, frac, "compact full")
    assert_mostly_close(scorer.full(planes, compact), scorer.full(planes, Support(support.offsets, dense)),
                        rtol, frac, "compact vs dense")
    view = random_views(3, 2, (14, 18), 6, device)
    got = scorer.selected(planes, compact, view)
    idx = view.cpu().reshape(2, *([1] * (want.dim() - 3)), 14, 18).expand(2, *want.shape[1:])
    assert_mostly_close(got, want.gather(0, idx), rtol, frac, "compact selected")


COMPACT_CASES = [
    # id, (adaptive k of the 8 outer supports, support radius, dilation)
    ("k1", (1, 1, 3)),
    ("k3", (3, 1, 3)),
    ("k7", (7, 1, 2)),
    ("k3_5x5", (3, 2, 2)),  # a denser window: Q = 25, k scaled as the engine does
]


@pytest.mark.parametrize("case", [c[1] for c in COMPACT_CASES], ids=[c[0] for c in COMPACT_CASES])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compact_correlation_at_borders_and_masked_supports(impl, device, case, dtype):
    """The learned correlation with compact supports, as the engine draws them: the fused CPU
    kernels take the slots themselves (only the drawn samples are warped), every other flavour
    their dense weights; all equal the plain float64 path, full and through selected views, at
    border pixels (wide dilation on a small image: drawn supports outside the reference image;
    wide baseline: samples leaving the sources) and next to masked reference pixels
    (`source_masks.masked_support`: drawn slots of weight 0, one pixel with only its centre)."""
    from patchflow.pipeline.source_masks import masked_support

    k, radius, dilation = case
    p = make_problem(33, S=3, N=3, C=8, G=4, H=15, W=17, baseline=0.9, rot=0.2, dtype=dtype)
    offsets = scoring.support_offsets(dilation, radius)
    Q = offsets.shape[0]
    mask = torch.ones(15, 17, dtype=torch.bool)
    mask[3:14, 4:15] = False
    mask[8, 9] = True  # an unmasked pixel whose every outer support is masked
    mask[:, 0] = False  # and a masked border column
    g = torch.Generator().manual_seed(7)
    weights = masked_support(torch.rand(Q, 15, 17, generator=g, dtype=torch.float64).to(dtype), mask, offsets)
    keep = max(1, round(k * (Q - 1) / 8))
    slots, wc = scoring.adaptive_support_slots(weights, keep, torch.Generator().manual_seed(8), centre=Q // 2)
    assert slots.shape == (keep + 1, 15, 17)
    p = dict(p, offsets=offsets, weights=scoring.dense_weights(slots, wc, Q))
    # the case exercises what it claims: drawn supports off the reference image, zero-weight slots
    u = torch.arange(17)[None, None] + offsets[slots, 0]
    v = torch.arange(15)[None, :, None] + offsets[slots, 1]
    assert bool(((u < 0) | (u >= 17) | (v < 0) | (v >= 15)).any())
    assert bool((wc == 0).any()) and bool((wc[1:, 8, 9] == 0).all()) and float(wc[0, 8, 9]) > 0
    inputs, planes, _ = scoring_inputs(p, device, "correlation")
    compact = Support(offsets.to(device), wc.to(device), slots=slots.to(device))
    want = reference(p, "correlation")
    plain_slots = scoring.support_correlation(*to_dtype(corr_args(dict(p, weights=wc), "cpu"), torch.float64),
                                              slots=slots)
    torch.testing.assert_close(plain_slots, want, atol=1e-12, rtol=0)
    scorer = scorer_for(impl, "correlation", inputs)
    assert scorer.compact == (impl == "fused-cpu")  # CUDA and plain take the dense weights
    seen = []

    def recording(fn):
        def call(*args, **kw):
            seen.append("slots" in kw)
            return fn(*args, **kw)
        return call

    scorer._full = recording(scorer._full)
    if scorer._selected is not None:
        scorer._selected = recording(scorer._selected)
    rtol, frac = tolerance(impl, dtype)
    got = scorer.full(planes, compact)
    assert got.shape == want.shape and got.dtype == (torch.float32 if impl == "fused-cuda" else dtype)
    assert_mostly_close(got, want, rtol, frac, "compact correlation full")
    view = random_views(3, 2, (15, 17), 9, device)
    idx = view.cpu().reshape(2, 1, 1, 15, 17).expand(2, *want.shape[1:])
    assert_mostly_close(scorer.selected(planes, compact, view), want.gather(0, idx), rtol, frac,
                        "compact correlation selected")
    assert seen and all(s == scorer.compact for s in seen)
    assert float(want[:, :, :, 8, 9].abs().max()) > 0  # the centre sample alone still scores


def test_correlation_with_grad(impl, device):
    """needs_grad: make_scorer gives the plain path (the fused kernels are forward-only) with
    the same values as the no-grad implementation, and gradients reach features and weights."""
    p = make_problem(32, S=3, N=3, C=8, G=2, H=12, W=15)
    inputs, planes, support = scoring_inputs(p, device, "correlation")
    view = random_views(3, 2, (12, 15), 4, device)
    fast = scorer_for(impl, "correlation", inputs)
    want_full, want_sel = fast.full(planes, support), fast.selected(planes, support, view)
    ref = inputs.ref.clone().requires_grad_(True)
    wts = support.weights.clone().requires_grad_(True)
    g_inputs = PhotometricInputs(ref, inputs.src, inputs.geometry, inputs.groups)
    g_support = Support(support.offsets, wts)
    grad = scorer_for(impl, "correlation", g_inputs, needs_grad=True)
    assert grad.implementation == "plain" and ("gradient" in grad.reason or impl == "plain")
    full = grad.full(planes, g_support)
    sel = grad.selected(planes, g_support, view)
    rtol, frac = tolerance(impl)
    assert_mostly_close(full, want_full, rtol, frac, "grad full")
    assert_mostly_close(sel, want_sel, rtol, frac, "grad selected")
    (full.square().sum() + sel.sum()).backward()
    for t in (ref, wts):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    if impl != "plain":  # the fused kernels refuse inputs that need a gradient
        with pytest.raises(RuntimeError, match="forward-only"):
            fast.full(planes, g_support)


# ---------------------------------------------------------------------------------------------
# invalid samples, known values, storage


def test_behind_camera_outside_and_flat_patches_are_invalid(impl, device):
    """A source looking the other way sees nothing (correlation 0, NCC_INVALID); so does one far
    off-image; a flat reference patch has no variance (NCC_INVALID); a pixel whose valid samples
    carry under NCC_MIN_WEIGHT_FRACTION of its weight is invalid too."""
    p = make_problem(3, S=3, N=2, C=8, G=2)
    T = p["src_T_ref"].clone()
    T[0, :3, :3] = _rot(torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64))  # looks backwards
    T[0, :3, 3] = 0.0
    T[1, :3, 3] = torch.tensor([50.0, 0.0, 0.0], dtype=torch.float64)  # everything leaves the image
    T[2, :3, 3] = torch.tensor([0.0, 0.0, -2.5], dtype=torch.float64)  # camera inside the depth range
    p["src_T_ref"] = T
    assert bool((p["depth"] < 2.5).any())  # source 2 has points on both sides
    rtol, frac = tolerance(impl)
    inputs, planes, support = scoring_inputs(p, device, "correlation")
    got = scorer_for(impl, "correlation", inputs).full(planes, support)
    assert float(got[0].abs().max()) == 0.0 and float(got[1].abs().max()) == 0.0
    assert_mostly_close(got, reference(p, "correlation"), rtol, frac, "behind/outside correlation")
    inputs, planes, support = scoring_inputs(p, device, "ncc")
    got = scorer_for(impl, "ncc", inputs).full(planes, support)
    assert bool((got[:2] == NCC_INVALID).all())
    assert_mostly_close(got, reference(p, "ncc"), rtol, frac, "behind/outside ncc")
    # flat reference patch on the left half; on the right half only the centre sample has weight
    q = make_problem(4, S=2, N=2)
    q["ref_img"][:, :, :6] = 0.5
    w = q["weights"].clone()
    w[:, :, 10:] = 0.0
    w[4, :, 10:] = 0.1
    w[0, :, 10:] = 1.0  # an off-centre sample with most of the weight, outside at the top row
    q["weights"] = w
    inputs, planes, support = scoring_inputs(q, device, "ncc")
    got = scorer_for(impl, "ncc", inputs).full(planes, support).cpu()
    want = reference(q, "ncc")
    assert bool((got[:, :, 2:-2, 2:4] == NCC_INVALID).all())  # flat: every sample inside the flat part
    assert bool((got[:, :, 0, 10:] == NCC_INVALID).all())  # top row: the heavy sample is outside
    assert bool((want > NCC_INVALID).any())
    assert_mostly_close(got, want, rtol, frac, "flat / low weight ncc")


def test_identity_pose_known_value(impl, device):
    """Same camera, identity pose, fronto-parallel planes: every supporting pixel maps to itself,
    so the correlation is sum_q w_q mean_c ref(q) src(q) over in-image q, computed here by hand."""
    p = make_problem(4, S=1, N=2, C=6, G=3, H=9, W=11, dilation=2)
    ref, src, w = p["ref_feat"], p["src_feat"][0], p["weights"]
    C, H, W = ref.shape
    # source: the same camera with a 1-pixel frame around it, so q' = q + (1, 1) never rounds
    # across the source border
    K_src = p["K_ref"][None].clone()
    K_src[0, :2, 2] += 1.0
    p["K_src"] = K_src
    p["src_feat"] = torch.nn.functional.pad(src, (1, 1, 1, 1), value=7.0)[None]
    p["src_T_ref"] = torch.eye(4, dtype=torch.float64)[None]
    p["normal"] = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)[None, :, None, None].expand(2, 3, H, W)
    inputs, planes, support = scoring_inputs(p, device, "correlation")
    got = scorer_for(impl, "correlation", inputs).full(planes, support).cpu()
    want = torch.zeros(3, H, W, dtype=torch.float64)
    for q, (dx, dy) in enumerate(p["offsets"].tolist()):
        for v in range(H):
            for u in range(W):
                x, y = u + dx, v + dy
                if 0 <= x < W and 0 <= y < H:
                    want[:, v, u] += w[q, v, u] * (ref[:, y, x] * src[:, y, x]).reshape(3, 2).mean(dim=1)
    tol = tolerance(impl)[0] * float(want.abs().max())
    for n in range(2):
        torch.testing.assert_close(got[0, n].double(), want, atol=tol, rtol=0)


def test_zero_weights_contribute_nothing(impl, device):
    """Zero support weights (what adaptive sampling leaves) contribute exactly nothing."""
    p = make_problem(6, S=2, N=2, C=8, G=2)
    keep = torch.rand(p["weights"].shape, generator=torch.Generator().manual_seed(1)) < 0.4
    p["weights"] = torch.where(keep, p["weights"], torch.zeros_like(p["weights"]))
    for kind in ("correlation", "ncc"):
        inputs, planes, support = scoring_inputs(p, device, kind)
        got = scorer_for(impl, kind, inputs).full(planes, support)
        assert_mostly_close(got, reference(p, kind), *tolerance(impl), f"zero weights {kind}")


def _strided(x: torch.Tensor) -> torch.Tensor:
    """Same values as x, stored with a stride of 2 along the last dimension (not contiguous)."""
    big = torch.zeros(*x.shape[:-1], 2 * x.shape[-1], dtype=x.dtype, device=x.device)
    big[..., ::2] = x
    return big[..., ::2]


def test_non_contiguous_inputs_give_the_same_result(impl, device):
    p = make_problem(5, S=2, N=3, C=8, G=2, H=10, W=14)
    geo = WarpGeometry(*(t.to(device) for t in (p["K_ref"], p["K_src"], p["src_T_ref"])))
    nc_geo = WarpGeometry(geo.K_ref.t().contiguous().t(), geo.K_src.transpose(1, 2).contiguous().transpose(1, 2),
                          _strided(geo.src_T_ref))
    depth, nrm = p["depth"].to(device), p["normal"].to(device)
    planes = Planes(depth, nrm)
    nc_planes = Planes(depth.transpose(1, 2).contiguous().transpose(1, 2), torch.cat([nrm, nrm[:, :1]], dim=1)[:, :3])
    off, w = p["offsets"].to(device), p["weights"].to(device)
    support, nc_support = Support(off, w), Support(off.t().contiguous().t(), _strided(w))
    ref, src = p["ref_feat"].to(device), p["src_feat"].to(device)
    pairs = [
        ("correlation", PhotometricInputs(ref, src, geo, 2),
         PhotometricInputs(ref.permute(1, 2, 0).contiguous().permute(2, 0, 1), _strided(src), nc_geo, 2)),
        ("ncc", PhotometricInputs(p["ref_img"].to(device), p["src_img"].to(device), geo),
         PhotometricInputs(_strided(p["ref_img"].to(device)), _strided(p["src_img"].to(device)), nc_geo)),
    ]
    assert not any(t.is_contiguous() for t in (*nc_planes.__dict__.values(), nc_support.weights, nc_geo.src_T_ref))
    for kind, a, b in pairs:
        want = scorer_for(impl, kind, a).full(planes, support)
        torch.testing.assert_close(scorer_for(impl, kind, b).full(nc_planes, nc_support), want, atol=0, rtol=0)


def test_bad_shapes_are_refused_by_name(impl, device):
    p = make_problem(7, S=1, N=1, C=4, G=2)
    inputs, planes, support = scoring_inputs(p, device, "correlation")
    with pytest.raises(ValueError, match="groups"):
        scorer_for(impl, "correlation", PhotometricInputs(inputs.ref, inputs.src, inputs.geometry, 3)).full(planes, support)
    with pytest.raises(ValueError, match="weights"):
        Support(support.offsets, support.weights[:-1])
    with pytest.raises(ValueError, match="weights"):
        scorer_for(impl, "correlation", inputs).full(planes, Support(support.offsets, support.weights[:, :, :-1]))
    with pytest.raises(ValueError, match="src"):
        PhotometricInputs(inputs.ref, inputs.src[:, :3], inputs.geometry)
    with pytest.raises(ValueError, match="normal"):
        scorer_for(impl, "correlation", inputs).full(Planes(planes.depth, planes.normal[:, :2]), support)


# ---------------------------------------------------------------------------------------------
# reprojection error


def _reprojection_problem(seed: int, device, dtype=torch.float64, S: int = 3, N: int = 4, H: int = 12,
                          W: int = 16, map_hw=(7, 9), invalid_value=3.0, mode="nearest"):
    from patchflow.pipeline.camera import scale_intrinsics

    """(SourceDepths, Planes, plain reprojection_error in `dtype` on cpu) of a random problem
    (drawn in float64, then cast)."""
    p = make_problem(seed, S=S, N=N, H=H, W=W, baseline=0.4, rot=0.1)
    g = torch.Generator().manual_seed(seed + 100)
    hm, wm = map_hw
    Kmap = torch.stack([torch.as_tensor(scale_intrinsics(k.numpy(), wm / W, hm / H)) for k in p["K_src"]])
    src_depth = 1.5 + 2.5 * torch.rand(S, hm, wm, generator=g, dtype=torch.float64)
    src_depth[torch.rand(S, hm, wm, generator=g) < 0.15] = 0.0  # invalid source pixels
    T = p["src_T_ref"].clone()
    T[0, :3, 3] = torch.tensor([0.0, 0.0, -2.5], dtype=torch.float64)  # source inside the depth range
    depth, K, Ks, T, src_depth, Kmap = (t.to(dtype) for t in (p["depth"], p["K_ref"], p["K_src"], T, src_depth, Kmap))
    geo = WarpGeometry(K.to(device), Ks.to(device), T.to(device))
    maps = SourceDepths(geo, tuple(m.to(device) for m in src_depth), tuple(k.to(device) for k in Kmap), mode,
                        invalid_value)
    want = reprojection_error(depth, K, Ks, T, src_depth, K_src_map=Kmap, mode=mode, invalid_value=invalid_value)
    return maps, Planes(depth.to(device)), want


def _reprojection_impl(impl, device):
    # Triton has no reprojection kernel: make_scorer gives the plain path on cuda
    return "plain" if impl == "fused-cuda" else impl


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reprojection_full_and_selected(impl, device, mode, seed):
    impl = _reprojection_impl(impl, device)
    maps, planes, want = _reprojection_problem(seed, device, mode=mode)
    scorer = scorer_for(impl, "reprojection", maps)
    got = scorer.full(planes)
    assert got.shape == want.shape == (3, 4, 12, 16)
    assert_mostly_close(got, want, 1e-9, 0.0, f"reprojection {mode}")
    assert bool((want < 3.0).any()) and bool((want == 3.0).any())
    view = random_views(3, 2, (12, 16), seed + 2, device)
    sel = scorer.selected(planes, None, view)
    assert torch.equal(sel.cpu(), got.cpu().gather(0, view.cpu()[:, None].expand(-1, 4, -1, -1)))
    # infinite invalid value: the same infinities
    maps_inf, _, want_inf = _reprojection_problem(seed, device, mode=mode, invalid_value=float("inf"))
    got_inf = scorer_for(impl, "reprojection", maps_inf).full(planes).cpu()
    assert torch.equal(torch.isinf(got_inf), torch.isinf(want_inf))
    fin = torch.isfinite(want_inf)
    torch.testing.assert_close(got_inf[fin].double(), want_inf[fin], atol=1e-9, rtol=0)
    # float32: the same up to rounding (a rare sample may round to another source pixel)
    maps32, planes32, want32 = _reprojection_problem(seed, device, dtype=torch.float32, mode=mode)
    got32 = scorer_for(impl, "reprojection", maps32).full(planes32)
    assert got32.dtype == torch.float32
    assert_mostly_close(got32, want32, 1e-4, 5e-3, f"reprojection {mode} f32")


def test_reprojection_missing_and_odd_sized_maps(impl, device):
    """A source without a map gives invalid_value everywhere; maps of different sizes cannot be
    stacked, so the selected views are gathered from the per-source results."""
    impl = _reprojection_impl(impl, device)
    maps, planes, want = _reprojection_problem(8, device)
    small = torch.nn.functional.interpolate(maps.maps[2][None, None], size=(5, 6), mode="nearest")[0, 0]
    from patchflow.pipeline.camera import scale_intrinsics

    K2 = torch.as_tensor(scale_intrinsics(maps.K_maps[2].cpu().numpy(), 6 / 9, 5 / 7), dtype=small.dtype).to(device)
    variants = [
        (SourceDepths(maps.geometry, (maps.maps[0], None, maps.maps[2]), (maps.K_maps[0], None, maps.K_maps[2]),
                      maps.mode, maps.invalid_value), {1}),
        (SourceDepths(maps.geometry, (maps.maps[0], maps.maps[1], small), (maps.K_maps[0], maps.K_maps[1], K2),
                      maps.mode, maps.invalid_value), set()),
    ]
    view = random_views(3, 2, (12, 16), 9, device)
    for m, missing in variants:
        assert m.stacked is None
        scorer = scorer_for(impl, "reprojection", m)
        got = scorer.full(planes)
        for s in range(3):
            if s in missing:
                assert bool((got[s] == 3.0).all())
            elif m.maps[s] is maps.maps[s]:
                assert_mostly_close(got[s], want[s], 1e-9, 0.0, f"source {s}")
        assert torch.equal(scorer.selected(planes, None, view), got.gather(0, view[:, None].expand(-1, 4, -1, -1)))


# ---------------------------------------------------------------------------------------------
# choosing the implementation


def _tiny_inputs(device="cpu"):
    p = make_problem(9, S=2, N=2, C=4, G=2, H=8, W=10)
    return scoring_inputs(p, device, "ncc")


def test_make_scorer_choice_and_reason(device):
    inputs, planes, support = _tiny_inputs(device)
    plain = make_scorer(PatchMatchOptions(fused_kernel="off"), device, False, inputs)
    assert plain.kind == "ncc" and plain.implementation == "plain" and "off" in plain.reason
    learned = PatchMatchOptions(scorer="learned", fused_kernel="off")
    assert make_scorer(learned, device, False, PhotometricInputs(inputs.ref, inputs.src, inputs.geometry)).kind == "correlation"
    grad = make_scorer(PatchMatchOptions(fused_kernel="on"), device, True, inputs)
    assert grad.implementation == "plain" and "gradient" in grad.reason
    meta = make_scorer(PatchMatchOptions(fused_kernel="on"), "meta", False, inputs)
    assert meta.implementation == "plain" and "no fused ncc kernel for meta" in meta.reason
    maps, _, _ = _reprojection_problem(0, device)
    assert make_scorer(PatchMatchOptions(), "cuda", False, maps).implementation == "plain"  # no CUDA kernel
    with pytest.raises(TypeError, match="SourceDepths"):
        make_scorer(PatchMatchOptions(), device, False, inputs, kind="reprojection")
    with pytest.raises(ValueError, match="unknown scorer kind"):
        make_scorer(PatchMatchOptions(), device, False, inputs, kind="census")


def test_auto_fallback_warns_once_and_on_raises(monkeypatch, caplog):
    """With the CPU extension disabled the way a user disables it (PATCHFLOW_NO_CPU_EXTENSION),
    'auto' logs a WARNING naming the reason and scores with the plain path; 'on' refuses."""
    from patchflow.pipeline import scorers
    from patchflow.pipeline.kernels import cpu

    monkeypatch.setenv("PATCHFLOW_NO_CPU_EXTENSION", "1")
    monkeypatch.setattr(cpu, "_ext", None)  # forget this process's loaded extension ...
    monkeypatch.setattr(cpu, "_error", None)  # ... and any earlier failure (restored afterwards)
    monkeypatch.setattr(scorers, "_warned", set())
    inputs, planes, support = _tiny_inputs("cpu")
    with caplog.at_level(logging.DEBUG, logger="patchflow.pipeline.scorers"):
        s = make_scorer(PatchMatchOptions(fused_kernel="auto"), "cpu", False, inputs)
        again = make_scorer(PatchMatchOptions(fused_kernel="auto"), "cpu", False, inputs)
    warnings = [r for r in caplog.records if r.name == "patchflow.pipeline.scorers" and r.levelno == logging.WARNING]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert "PATCHFLOW_NO_CPU_EXTENSION" in warnings[0].getMessage() and "plain" in warnings[0].getMessage()
    debug = [r.getMessage() for r in caplog.records if r.name == "patchflow.pipeline.scorers" and r.levelno == logging.DEBUG]
    assert len(debug) == 2 and all("ncc scorer on cpu: plain" in m for m in debug)
    assert s.implementation == again.implementation == "plain" and "PATCHFLOW_NO_CPU_EXTENSION" in s.reason
    g = inputs.geometry
    want = scoring.support_ncc(inputs.ref, inputs.src, planes.depth, planes.normal, g.K_ref, g.K_src, g.src_T_ref,
                               support.offsets, support.weights)
    torch.testing.assert_close(s.full(planes, support), want, atol=0, rtol=0)
    with pytest.raises(RuntimeError, match="fused_kernel='on'.*PATCHFLOW_NO_CPU_EXTENSION"):
        make_scorer(PatchMatchOptions(fused_kernel="on"), "cpu", False, inputs)


# ---------------------------------------------------------------------------------------------
# the shape-check helper


def test_check_shape():
    x = torch.zeros(2, 3, 4, 5)
    d = check_shape(x, ["S", "3", "H", "W"], "x")
    assert d == {"S": 2, "H": 4, "W": 5}
    check_shape(torch.zeros(7, 4, 5), ["N", "H", "W"], "depth", d)
    assert d["N"] == 7
    with pytest.raises(ValueError, match=r"depth must be \(N=7, H=4, W=5\), got \(7, 4, 6\)"):
        check_shape(torch.zeros(7, 4, 6), ["N", "H", "W"], "depth", d)
    with pytest.raises(ValueError, match=r"x must be \(S, 3, H, W\), got \(2, 2, 4, 5\)"):
        check_shape(torch.zeros(2, 2, 4, 5), ["S", "3", "H", "W"], "x")
    with pytest.raises(ValueError, match="got \\(2, 3\\)"):
        check_shape(torch.zeros(2, 3), ["S", "3", "H", "W"], "x")
    with pytest.raises(ValueError, match="must be"):
        check_shape(torch.zeros(2, 3), ["A", "A"], "square")
    check_shape(torch.zeros(2, 9), ["*", "9"], "any")


# ---------------------------------------------------------------------------------------------
# the Triton kernels without a GPU


def _triton_importable() -> bool:
    try:
        import triton  # noqa: F401

        return True
    except Exception:  # noqa: BLE001
        return False


@pytest.mark.skipif(not _triton_importable(), reason="triton is not installed (optional, CUDA path)")
def test_triton_interpreter_runs_the_suite(tmp_path):
    """The Triton programs, interpreted (TRITON_INTERPRET=1) on cpu tensors, pass the parity
    suite's small cases as implementation 'fused-cuda'."""
    env = dict(os.environ, TRITON_INTERPRET="1", PYTHONPATH=os.pathsep.join([str(REPO)] + sys.path))
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(Path(__file__)),
         "-k", "fused-cuda and (small or groups or selected or compact)"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0 and " passed" in res.stdout, res.stdout[-3000:] + res.stderr[-2000:]
