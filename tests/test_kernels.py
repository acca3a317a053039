"""Fused supporting-pixel kernels (`pipeline/kernels/`) against the plain PyTorch path
(`pipeline/scoring.py`).

Runs on the `--device` of tests/conftest.py: the C++/OpenMP extension on cpu (JIT-built once per
machine, ~45 s on 2 cores the first time, then cached), the Triton kernels on cuda. On cpu the
float64 cases must match to 1e-9 (same masks exactly); float32 cases may differ where float
rounding moves a sample across an image border or a variance across NCC_MIN_VAR, so they check
that all but a tiny fraction of outputs agree to ~1e-4 relative.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipeline import scoring
from pipeline.kernels import get_support_correlation, get_support_ncc, unavailable_reason

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# problem generator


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
    channels: int | None = None,
):
    """Random plane-sweep problem: returns dict of plain-path keyword arguments (cpu tensors)."""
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
    c = channels or C
    ref_feat = torch.randn(c, H, W, generator=g, dtype=dtype)
    src_feat = torch.randn(S, c, hs, ws, generator=g, dtype=dtype)
    ref_img = torch.rand(1, H, W, generator=g, dtype=dtype)
    src_img = torch.rand(S, 1, hs, ws, generator=g, dtype=dtype)
    return dict(
        ref_feat=ref_feat, src_feat=src_feat, ref_img=ref_img, src_img=src_img, depth=depth,
        normal=nrm, K_ref=K, K_src=K_src, src_T_ref=T, offsets=offsets, weights=weights, groups=G,
    )


def corr_args(p, device):
    keys = ["ref_feat", "src_feat", "depth", "normal", "K_ref", "K_src", "src_T_ref", "offsets", "weights"]
    return [p[k].to(device) for k in keys] + [p["groups"]]


def ncc_args(p, device):
    keys = ["ref_img", "src_img", "depth", "normal", "K_ref", "K_src", "src_T_ref", "offsets", "weights"]
    return [p[k].to(device) for k in keys]


def to_dtype(args, dtype):
    return [a.to(dtype) if torch.is_tensor(a) and a.is_floating_point() else a for a in args]


def assert_mostly_close(got, want, rtol, max_bad_fraction, label=""):
    """All elements within rtol * max|want| (+ tiny abs), except at most max_bad_fraction."""
    assert got.shape == want.shape, (got.shape, want.shape)
    got = got.detach().double().cpu()
    want = want.detach().double().cpu()
    assert torch.isfinite(got).all(), f"{label}: non-finite fused output"
    scale = max(float(want.abs().max()), 1e-6)
    bad = (got - want).abs() > rtol * scale + 1e-7
    frac = float(bad.double().mean())
    worst = float((got - want).abs().max())
    assert frac <= max_bad_fraction, f"{label}: {frac:.2e} of outputs differ (worst {worst:.3g}, scale {scale:.3g})"


def exact_tolerance(device):
    """(rtol, bad fraction) for float64 inputs: exact masks on cpu; Triton computes in float32."""
    return (1e-9, 0.0) if torch.device(device).type == "cpu" else (1e-4, 2e-3)


@pytest.fixture(scope="module")
def fused(device):
    corr = get_support_correlation(device)
    ncc = get_support_ncc(device)
    assert corr is not None and ncc is not None, f"fused kernels unavailable on {device}: {unavailable_reason(device)}"
    return corr, ncc


# ---------------------------------------------------------------------------------------------
# equivalence over random cases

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
def test_correlation_matches_plain_float64(fused, device, case, seed):
    p = make_problem(seed, **case)
    args = corr_args(p, device)
    want = scoring.support_correlation(*args)
    got = fused[0](*args)
    assert got.shape == (case["S"], case["N"], case["G"], *p["depth"].shape[1:])
    rtol, frac = exact_tolerance(device)
    assert_mostly_close(got, want, rtol, frac, "correlation f64")
    assert float(want.abs().max()) > 0  # the case exercises something


@pytest.mark.parametrize("case", [c[1] for c in CASES], ids=[c[0] for c in CASES])
@pytest.mark.parametrize("seed", [0, 1])
def test_ncc_matches_plain_float64(fused, device, case, seed):
    p = make_problem(seed + 10, **case)
    args = ncc_args(p, device)
    want = scoring.support_ncc(*args)
    got = fused[1](*args)
    assert got.shape == (case["S"], case["N"], *p["depth"].shape[1:])
    rtol, frac = exact_tolerance(device)
    assert_mostly_close(got, want, rtol, frac, "ncc f64")
    assert bool((want > scoring.NCC_INVALID).any())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ncc_selected_views_match_the_full_result(device, dtype):
    """NCC against per-pixel selected sources = the full (S, N, H, W) result gathered there."""
    fn = scoring.ncc_selected_fn(device, "on")
    p = make_problem(30, S=4, N=5, H=14, W=18, dtype=dtype)
    args = ncc_args(p, device)
    g = torch.Generator().manual_seed(3)
    view = torch.stack([torch.randperm(4, generator=g)[:3] for _ in range(14 * 18)], -1).reshape(3, 14, 18)
    view = view.to(device)
    got = fn(*args, view)
    assert got.shape == (3, 5, 14, 18) and got.dtype == dtype
    want = scoring.support_ncc(*to_dtype(args, torch.float64)).gather(0, view[:, None].expand(-1, 5, -1, -1))
    rtol, frac = exact_tolerance(device) if dtype == torch.float64 else (1e-4, 2e-3)
    assert_mostly_close(got, want, rtol, frac, "ncc selected")
    assert bool((want > scoring.NCC_INVALID).any())
    # the same view twice gives the same rows; an index out of range is refused
    twice = fn(*args, view[:1].expand(2, -1, -1).contiguous())
    assert torch.equal(twice[0], twice[1])
    if torch.device(device).type == "cpu":
        with pytest.raises(ValueError, match="view indices"):
            fn(*args, torch.full((1, 14, 18), 4, dtype=torch.int64))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_correlation_selected_views_match_the_full_result(device, dtype):
    """Correlation against per-pixel selected sources = the full result gathered there; the
    plain (gradient) path gives the same."""
    p = make_problem(32, S=4, N=3, C=16, G=4, H=12, W=15, dtype=dtype)
    args = corr_args(p, device)
    g = torch.Generator().manual_seed(4)
    view = torch.stack([torch.randperm(4, generator=g)[:2] for _ in range(12 * 15)], -1).reshape(2, 12, 15).to(device)
    got = scoring.correlation_selected_fn(device, "on")(*args, view)
    assert got.shape == (2, 3, 4, 12, 15)
    want = scoring.support_correlation(*to_dtype(args, torch.float64)).gather(0, view[:, None, None].expand(-1, 3, 4, -1, -1))
    rtol, frac = exact_tolerance(device) if dtype == torch.float64 else (1e-4, 2e-3)
    assert_mostly_close(got, want, rtol, frac, "correlation selected")
    plain = scoring.correlation_selected_fn(device, "on", needs_grad=True)(*args, view)
    assert_mostly_close(plain, want, 1e-9 if dtype == torch.float64 else 1e-4, 0.0 if dtype == torch.float64 else 2e-3,
                        "correlation selected plain")
    if torch.device(device).type == "cpu":
        with pytest.raises(ValueError, match="view indices"):
            scoring.correlation_selected_fn(device, "on")(*args, torch.full((1, 12, 15), 7))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compact_supports_match_dense_weights(dtype):
    """Adaptive sampling as compact slots (only the drawn samples warped) = the dense weights
    with zeros elsewhere, for the full and the selected-view NCC, fused and plain."""
    compact = scoring.compact_ncc_fns("cpu", "on")
    assert compact is not None
    full_fn, sel_fn = compact
    p = make_problem(31, S=3, N=4, H=14, W=18, dtype=dtype)
    args = ncc_args(p, "cpu")
    *head, w = args
    g = torch.Generator().manual_seed(5)
    slots, wc = scoring.adaptive_support_slots(w, 3, g)
    assert slots.shape == (4, 14, 18) and torch.all(slots[0] == 4)  # centre first (infinite key)
    torch.testing.assert_close(wc.sum(0), w.sum(0))
    dense = scoring.dense_weights(slots, wc, w.shape[0])
    assert torch.all((dense > 0).sum(0) == 4)
    rtol, frac = (1e-9, 0.0) if dtype == torch.float64 else (1e-4, 2e-3)
    want = scoring.support_ncc(*to_dtype(head, torch.float64), dense.double())
    assert_mostly_close(full_fn(*head, wc, slots=slots), want, rtol, frac, "compact full")
    assert_mostly_close(scoring.support_ncc(*head, wc, slots=slots), want, 1e-3 if dtype == torch.float32 else rtol,
                        2e-2 if dtype == torch.float32 else 0.0, "compact plain")
    view = torch.stack([torch.randperm(3, generator=g)[:2] for _ in range(14 * 18)], -1).reshape(2, 14, 18)
    got = sel_fn(*head, wc, view, slots=slots)
    assert_mostly_close(got, want.gather(0, view[:, None].expand(-1, 4, -1, -1)), rtol, frac, "compact selected")
    with pytest.raises(ValueError, match="slot indices"):
        full_fn(*head, wc, slots=torch.full_like(slots, w.shape[0]))
    with pytest.raises(ValueError, match="weights must be"):
        full_fn(*head, w, slots=slots)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_matches_plain(fused, device, seed):
    p = make_problem(seed + 20, S=3, N=4, C=16, G=4, H=16, W=20, baseline=0.6, dtype=torch.float32)
    args = corr_args(p, device)
    want = scoring.support_correlation(*to_dtype(args, torch.float64))
    got = fused[0](*args)
    assert got.dtype == torch.float32
    plain32 = scoring.support_correlation(*args)
    assert_mostly_close(got, want, 1e-4, 2e-3, "correlation f32 vs f64 plain")
    assert_mostly_close(got, plain32, 1e-4, 2e-3, "correlation f32 vs f32 plain")
    nargs = ncc_args(p, device)
    got = fused[1](*nargs)
    assert got.dtype == torch.float32
    # the fused NCC accumulates its moments in float64: close to the float64 plain path ...
    assert_mostly_close(got, scoring.support_ncc(*to_dtype(nargs, torch.float64)), 1e-4, 2e-3, "ncc f32")
    # ... and to the float32 plain path up to that path's own cancellation error
    assert_mostly_close(got, scoring.support_ncc(*nargs), 1e-3, 2e-2, "ncc f32 vs f32 plain")


def test_behind_camera_and_outside(fused, device):
    """A source looking the other way sees nothing (0 / NCC_INVALID); so does one far off-image."""
    p = make_problem(3, S=3, N=2, C=8, G=2)
    T = p["src_T_ref"].clone()
    T[0, :3, :3] = _rot(torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64))  # looks backwards
    T[0, :3, 3] = 0.0
    T[1, :3, 3] = torch.tensor([50.0, 0.0, 0.0], dtype=torch.float64)  # everything leaves the image
    T[2, :3, 3] = torch.tensor([0.0, 0.0, -2.5], dtype=torch.float64)  # camera inside the depth range
    p["src_T_ref"] = T
    args = corr_args(p, device)
    want = scoring.support_correlation(*args)
    got = fused[0](*args)
    assert float(got[0].abs().max()) == 0.0
    assert float(got[1].abs().max()) == 0.0
    behind = (p["depth"] < 2.5).any()
    assert behind  # source 2 has points on both sides
    rtol, frac = exact_tolerance(device)
    assert_mostly_close(got, want, rtol, frac, "behind/outside correlation")
    nargs = ncc_args(p, device)
    got_n = fused[1](*nargs)
    assert bool((got_n[:2] == scoring.NCC_INVALID).all())
    assert_mostly_close(got_n, scoring.support_ncc(*nargs), rtol, frac, "behind/outside ncc")


def test_identity_pose_known_value(fused, device):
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
    # fronto-parallel planes: every supporting ray hits its plane in front of the camera
    p["normal"] = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)[None, :, None, None].expand(2, 3, H, W)
    args = corr_args(p, device)
    got = fused[0](*args).cpu()
    want = torch.zeros(3, H, W, dtype=torch.float64)
    for q, (dx, dy) in enumerate(p["offsets"].tolist()):
        for v in range(H):
            for u in range(W):
                x, y = u + dx, v + dy
                if 0 <= x < W and 0 <= y < H:
                    prod = (ref[:, y, x] * src[:, y, x]).reshape(3, 2).mean(dim=1)
                    want[:, v, u] += w[q, v, u] * prod
    tol = 1e-9 if torch.device(device).type == "cpu" else 1e-4
    torch.testing.assert_close(got[0, 0].double(), want, atol=tol * float(want.abs().max()), rtol=0)
    torch.testing.assert_close(got[0, 1].double(), want, atol=tol * float(want.abs().max()), rtol=0)


def _strided(x: torch.Tensor) -> torch.Tensor:
    """Same values as x, stored with a stride of 2 along the last dimension (not contiguous)."""
    big = torch.zeros(*x.shape[:-1], 2 * x.shape[-1], dtype=x.dtype, device=x.device)
    big[..., ::2] = x
    return big[..., ::2]


def test_non_contiguous_inputs(fused, device):
    p = make_problem(5, S=2, N=3, C=8, G=2, H=10, W=14)
    args = corr_args(p, device)
    ref, src, depth, nrm, K, Ks, T, off, w, G = args
    nc = [
        ref.permute(1, 2, 0).contiguous().permute(2, 0, 1),  # channel-last storage
        _strided(src),
        depth.transpose(1, 2).contiguous().transpose(1, 2),
        torch.cat([nrm, nrm[:, :1]], dim=1)[:, :3],
        K.t().contiguous().t(),
        Ks.transpose(1, 2).contiguous().transpose(1, 2),
        _strided(T),
        off.t().contiguous().t(),
        _strided(w),
        G,
    ]
    assert not any(t.is_contiguous() for t in nc[:9])
    want = fused[0](*args)
    torch.testing.assert_close(fused[0](*nc), want, atol=0, rtol=0)
    rtol, frac = exact_tolerance(device)
    assert_mostly_close(want, scoring.support_correlation(*args), rtol, frac, "contiguous")
    img = ncc_args(p, device)
    img_nc = [_strided(img[0]), _strided(img[1])] + nc[2:9]
    torch.testing.assert_close(fused[1](*img_nc), fused[1](*img), atol=0, rtol=0)


def test_zero_weights_skip_samples(fused, device):
    """Adaptive sampling: zero weights contribute exactly nothing (the kernels skip them)."""
    p = make_problem(6, S=2, N=2, C=8, G=2)
    w = p["weights"].clone()
    keep = torch.rand(w.shape, generator=torch.Generator().manual_seed(1)) < 0.4
    w = torch.where(keep, w, torch.zeros_like(w))
    p["weights"] = w
    args = corr_args(p, device)
    rtol, frac = exact_tolerance(device)
    assert_mostly_close(fused[0](*args), scoring.support_correlation(*args), rtol, frac, "zero weights")
    nargs = ncc_args(p, device)
    assert_mostly_close(fused[1](*nargs), scoring.support_ncc(*nargs), rtol, frac, "zero weights ncc")


def test_forward_only_and_validation(fused, device):
    p = make_problem(7, S=1, N=1, C=4, G=2)
    args = corr_args(p, device)
    args[0] = args[0].clone().requires_grad_(True)
    with pytest.raises(RuntimeError, match="forward-only"):
        fused[0](*args)
    with torch.no_grad():
        out = fused[0](*args)
    assert not out.requires_grad
    bad = corr_args(p, device)
    bad[-1] = 3  # 4 channels, 3 groups
    with pytest.raises(ValueError, match="groups"):
        fused[0](*bad)
    bad = corr_args(p, device)
    bad[8] = bad[8][:, :-1]
    with pytest.raises(ValueError, match="weights"):
        fused[0](*bad)
    nargs = ncc_args(p, device)
    nargs[0] = torch.cat([nargs[0], nargs[0]])
    with pytest.raises(ValueError, match="ref_img"):
        fused[1](*nargs)


def test_selection():
    assert get_support_correlation("meta") is None
    assert get_support_ncc(torch.device("meta")) is None
    assert unavailable_reason("meta")


def test_threads_respected(device):
    """Same result with 1 thread as with the default (per-pixel work is independent)."""
    if torch.device(device).type != "cpu":
        pytest.skip("thread count is a CPU property")
    corr = get_support_correlation("cpu")
    p = make_problem(8, S=2, N=3, C=8, G=2, H=14, W=18)
    args = corr_args(p, "cpu")
    n = torch.get_num_threads()
    a = corr(*args)
    torch.set_num_threads(1)
    try:
        from pipeline.kernels import cpu

        assert cpu.load_extension().num_threads() == 1
        b = corr(*args)
    finally:
        torch.set_num_threads(n)
    torch.testing.assert_close(a, b, atol=0, rtol=0)


def _triton_importable() -> bool:
    try:
        import triton  # noqa: F401

        return True
    except Exception:  # noqa: BLE001
        return False


@pytest.mark.skipif(not _triton_importable(), reason="triton is not installed (optional, CUDA path)")
def test_triton_interpreter_matches_plain(tmp_path):
    """The Triton programs run under TRITON_INTERPRET=1 on cpu tensors against the plain path."""
    script = tmp_path / "check.py"
    script.write_text(
        "import torch\n"
        "from tests.test_kernels import make_problem, corr_args, ncc_args, assert_mostly_close, to_dtype\n"
        "from pipeline import scoring\n"
        "from pipeline.kernels import triton_kernels as tk\n"
        "assert tk.unavailable_reason() is None, tk.unavailable_reason()\n"
        "for seed, kw in [(0, dict(S=2, N=2, C=12, G=3, H=9, W=11)), (1, dict(S=1, N=2, C=8, G=4, H=8, W=10, baseline=1.5))]:\n"
        "    p = make_problem(seed, dtype=torch.float32, **kw)\n"
        "    a = corr_args(p, 'cpu')\n"
        "    assert_mostly_close(tk.support_correlation(*a), scoring.support_correlation(*to_dtype(a, torch.float64)), 1e-4, 5e-3, 'triton corr')\n"
        "    n = ncc_args(p, 'cpu')\n"
        "    assert_mostly_close(tk.support_ncc(*n), scoring.support_ncc(*to_dtype(n, torch.float64)), 1e-4, 5e-3, 'triton ncc')\n"
        "print('ok')\n"
    )
    env = dict(os.environ, TRITON_INTERPRET="1", PYTHONPATH=os.pathsep.join([str(REPO)] + sys.path))
    res = subprocess.run([sys.executable, str(script)], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-3000:]


# ---------------------------------------------------------------------------------------------
# reprojection error (geometric consistency), CPU kernel


def _reprojection_problem(seed: int, dtype=torch.float64, S: int = 3, N: int = 4, H: int = 12, W: int = 16,
                          map_hw=(7, 9)):
    from pipeline.camera import scale_intrinsics

    p = make_problem(seed, S=S, N=N, H=H, W=W, baseline=0.4, rot=0.1, dtype=dtype)
    g = torch.Generator().manual_seed(seed + 100)
    hm, wm = map_hw
    Kmap = torch.stack(
        [torch.as_tensor(scale_intrinsics(k.numpy(), wm / W, hm / H), dtype=dtype) for k in p["K_src"]]
    )
    src_depth = (1.5 + 2.5 * torch.rand(S, hm, wm, generator=g, dtype=torch.float64)).to(dtype)
    src_depth[torch.rand(S, hm, wm, generator=g) < 0.15] = 0.0  # invalid source pixels
    return p, src_depth, Kmap


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reprojection_error_matches_plain(mode, seed):
    from pipeline.geometry import reprojection_error
    from pipeline.kernels import get_reprojection_error

    fn = get_reprojection_error("cpu")
    assert fn is not None
    p, src_depth, Kmap = _reprojection_problem(seed)
    T = p["src_T_ref"].clone()
    T[0, :3, 3] = torch.tensor([0.0, 0.0, -2.5], dtype=torch.float64)  # source inside the depth range
    args = (p["depth"], p["K_ref"], p["K_src"], T, src_depth)
    for kmap in (None, Kmap):
        want = reprojection_error(*args, K_src_map=kmap, mode=mode, invalid_value=3.0)
        got = fn(*args, K_src_map=kmap, mode=mode, invalid_value=3.0)
        assert got.shape == want.shape == (3, 4, 12, 16)
        assert_mostly_close(got, want, 1e-9, 0.0, f"reprojection {mode}")
        assert bool((want < 3.0).any()) and bool((want == 3.0).any())
    inf_want = reprojection_error(*args, K_src_map=Kmap, mode=mode)
    inf_got = fn(*args, K_src_map=Kmap, mode=mode)
    assert torch.equal(torch.isinf(inf_got), torch.isinf(inf_want))
    fin = torch.isfinite(inf_want)
    torch.testing.assert_close(inf_got[fin], inf_want[fin], atol=1e-9, rtol=0)
    # float32: the same up to rounding (a rare sample may round to another source pixel)
    a32 = [t.float() for t in args]
    got32 = fn(*a32, K_src_map=Kmap.float(), mode=mode, invalid_value=3.0)
    want32 = reprojection_error(*a32, K_src_map=Kmap.float(), mode=mode, invalid_value=3.0)
    assert got32.dtype == torch.float32
    assert_mostly_close(got32, want32, 1e-4, 5e-3, f"reprojection {mode} f32")


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_reprojection_error_selected_views(mode):
    """Through per-pixel selected sources = the full result gathered there."""
    from pipeline.kernels import get_reprojection_error, get_reprojection_error_selected

    p, src_depth, Kmap = _reprojection_problem(7)
    args = (p["depth"], p["K_ref"], p["K_src"], p["src_T_ref"], src_depth)
    g = torch.Generator().manual_seed(2)
    view = torch.stack([torch.randperm(3, generator=g)[:2] for _ in range(12 * 16)], -1).reshape(2, 12, 16)
    full = get_reprojection_error("cpu")(*args, K_src_map=Kmap, mode=mode, invalid_value=3.0)
    got = get_reprojection_error_selected("cpu")(*args, view, K_src_map=Kmap, mode=mode, invalid_value=3.0)
    assert got.shape == (2, 4, 12, 16)
    assert torch.equal(got, full.gather(0, view[:, None].expand(-1, 4, -1, -1)))
    assert bool((got < 3.0).any())
    with pytest.raises(ValueError, match="view indices"):
        get_reprojection_error_selected("cpu")(*args, torch.full((1, 12, 16), 3), K_src_map=Kmap, mode=mode)


def test_reprojection_error_cuda_is_plain():
    from pipeline.kernels import get_reprojection_error

    assert get_reprojection_error("cuda") is None


def test_stale_build_lock_is_removed_but_a_fresh_one_kept(tmp_path):
    """A lock left by a killed build must not block every later load forever."""
    import os
    import time

    from pipeline.kernels import cpu

    lock = tmp_path / "lock"
    lock.write_text("")
    cpu._remove_stale_build_lock(tmp_path)
    assert lock.exists(), "a fresh lock belongs to a build in progress"
    old = time.time() - cpu.STALE_BUILD_LOCK_S - 60
    os.utime(lock, (old, old))
    cpu._remove_stale_build_lock(tmp_path)
    assert not lock.exists()
    cpu._remove_stale_build_lock(tmp_path)  # no lock: nothing to do


def test_build_folder_is_per_checkout(tmp_path, monkeypatch):
    """Two checkouts (same source text, other paths) get their own build folders, so neither
    rebuilds the other's extension; the same checkout always maps to the same folder."""
    from pipeline.kernels import cpu

    here = cpu.source_hash()
    assert cpu.source_hash() == here
    copy = tmp_path / "csrc" / cpu.SOURCES[0].name
    copy.parent.mkdir()
    copy.write_bytes(cpu.SOURCES[0].read_bytes())
    monkeypatch.setattr(cpu, "SOURCES", [copy])
    assert cpu.source_hash() != here
