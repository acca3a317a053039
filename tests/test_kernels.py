"""Fused supporting-pixel kernels (`pipeline/kernels/`): lookup, build and availability, and
the checks the kernels make themselves (forward only, index ranges, threads).

Their results against the plain path are tested once, with every other implementation, by the
parity suite of tests/test_scorers.py. Runs on the `--device` of tests/conftest.py: the
C++/OpenMP extension on cpu (JIT-built once per machine, ~45 s on 2 cores the first time, then
cached), the Triton kernels on cuda.
"""
from __future__ import annotations

import pytest
import torch

from patchflow.pipeline.kernels import KERNELS, KernelUnavailable, lookup, unavailable_reason
from tests.test_scorers import corr_args, make_problem, ncc_args


@pytest.fixture(scope="module")
def fused(device):
    """(correlation, ncc) kernels of `device`; they must be available where a kernel exists."""
    reason = unavailable_reason(device)
    assert reason is None, f"fused kernels unavailable on {device}: {reason}"
    return lookup("support_correlation", device), lookup("support_ncc", device)


def test_lookup_per_device_type():
    assert set(KERNELS["cuda"]) < set(KERNELS["cpu"])
    for name in KERNELS["cpu"]:
        assert callable(lookup(name, "cpu")), name
    assert lookup("support_correlation", "meta") is None
    assert lookup("support_ncc", torch.device("meta")) is None
    assert lookup("reprojection_error", "cuda") is None  # no CUDA version: the plain path is fast there
    assert lookup("support_ncc_selected", "cuda") is None
    assert lookup("no_such_kernel", "cpu") is None
    assert unavailable_reason("meta")


def test_lookup_raises_when_the_extension_is_disabled(monkeypatch):
    from patchflow.pipeline.kernels import cpu

    monkeypatch.setenv("PATCHFLOW_NO_CPU_EXTENSION", "1")
    monkeypatch.setattr(cpu, "_ext", None)
    monkeypatch.setattr(cpu, "_error", None)
    with pytest.raises(KernelUnavailable, match="PATCHFLOW_NO_CPU_EXTENSION"):
        lookup("support_ncc", "cpu")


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


def test_cpu_kernels_check_index_ranges():
    """Per-pixel source indices and compact-support slots out of range are refused."""
    p = make_problem(8, S=3, N=2, H=12, W=15)
    nargs, cargs = ncc_args(p, "cpu"), corr_args(p, "cpu")
    *head, w = nargs
    with pytest.raises(ValueError, match="view indices"):
        lookup("support_ncc_selected", "cpu")(*nargs, torch.full((1, 12, 15), 3))
    with pytest.raises(ValueError, match="view indices"):
        lookup("support_correlation_selected", "cpu")(*cargs, torch.full((1, 12, 15), 7))
    slots = torch.full((2, 12, 15), 4)
    with pytest.raises(ValueError, match="slot indices"):
        lookup("support_ncc", "cpu")(*head, w[:2], slots=torch.full_like(slots, 9))
    with pytest.raises(ValueError, match="weights must be"):
        lookup("support_ncc", "cpu")(*head, w, slots=slots)
    *chead, cw, groups = cargs
    view = torch.zeros(1, 12, 15, dtype=torch.int64)
    for name, tail in (("support_correlation", ()), ("support_correlation_selected", (view,))):
        with pytest.raises(ValueError, match="slot indices"):
            lookup(name, "cpu")(*chead, cw[:2], groups, *tail, slots=torch.full_like(slots, -1))
        with pytest.raises(ValueError, match="weights must be"):
            lookup(name, "cpu")(*chead, cw, groups, *tail, slots=slots)
        with pytest.raises(ValueError, match="slots must be"):
            lookup(name, "cpu")(*chead, cw[:2], groups, *tail, slots=slots.float())
    depth, K, Ks, T = p["depth"], p["K_ref"], p["K_src"], p["src_T_ref"]
    maps = torch.ones(3, 6, 8, dtype=depth.dtype)
    with pytest.raises(ValueError, match="view indices"):
        lookup("reprojection_error_selected", "cpu")(depth, K, Ks, T, maps, torch.full((1, 12, 15), 3))


def test_threads_respected(device):
    """Same result with 1 thread as with the default (per-pixel work is independent)."""
    if torch.device(device).type != "cpu":
        pytest.skip("thread count is a CPU property")
    corr = lookup("support_correlation", "cpu")
    p = make_problem(8, S=2, N=3, C=8, G=2, H=14, W=18)
    args = corr_args(p, "cpu")
    n = torch.get_num_threads()
    a = corr(*args)
    torch.set_num_threads(1)
    try:
        from patchflow.pipeline.kernels import cpu

        assert cpu.load_extension().num_threads() == 1
        b = corr(*args)
    finally:
        torch.set_num_threads(n)
    torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_stale_build_lock_is_removed_but_a_fresh_one_kept(tmp_path):
    """A lock left by a killed build must not block every later load forever."""
    import os
    import time

    from patchflow.pipeline.kernels import cpu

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
    from patchflow.pipeline.kernels import cpu

    here = cpu.source_hash()
    assert cpu.source_hash() == here
    copy = tmp_path / "csrc" / cpu.SOURCES[0].name
    copy.parent.mkdir()
    copy.write_bytes(cpu.SOURCES[0].read_bytes())
    monkeypatch.setattr(cpu, "SOURCES", [copy])
    assert cpu.source_hash() != here


def test_build_folder_is_per_torch_build(tmp_path, monkeypatch):
    """Under TORCH_EXTENSIONS_DIR too, the folder names the Python and torch versions: a .so of
    one torch build never loads into another, and one release's leftover build lock (torch 2.14
    leaves the file) never stalls another's load."""
    from patchflow.pipeline.kernels import cpu

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    a = cpu.build_dir()
    assert a.parent.parent == tmp_path and a.parent.name.endswith(f"torch{cpu.torch.__version__}")
    monkeypatch.setattr(cpu.torch, "__version__", "9.9.9+other")
    b = cpu.build_dir()
    assert b != a and b.parent.name.endswith("torch9.9.9+other") and b.name == a.name
