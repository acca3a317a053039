"""CPU fused kernels: JIT build of `pipeline/csrc/support_kernels.cpp` (C++/OpenMP) and the
Python wrappers with the plain path's signatures (`pipeline/scoring.py` support_correlation and
support_ncc, `pipeline/geometry.py` reprojection_error).

Owns building, caching and calling the extension; it must not change the results of the plain
path (same conventions, same masks). Forward only: the wrappers refuse inputs that need a
gradient. The build runs once per machine and torch build into
`<TORCH_EXTENSIONS_DIR or ~/.cache/patchflow/torch_extensions>/<python>-<torch>`, in a folder keyed by a hash of the
source (an edited source never overwrites a loaded .so), with a one-line note on stderr when it
compiles; it needs `ninja` (a dependency) and a C++ compiler with OpenMP.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import torch
from torch import Tensor

from patchflow.pipeline.checks import check_shape, check_support_args
from patchflow.pipeline.geometry import MIN_Z, NCC_INVALID, NCC_MIN_VAR, NCC_MIN_WEIGHT_FRACTION

log = logging.getLogger(__name__)

CSRC = Path(__file__).resolve().parents[1] / "csrc"
SOURCES = [CSRC / "support_kernels.cpp"]
EXT_NAME = "patchflow_support_kernels"

_lock = threading.Lock()
_ext = None
_error: str | None = None
_build_seconds: float | None = None


# -fno-trapping-math: without it GCC keeps the branch-free validity masks of the warp as
# branches (an ordered compare may trap) and does not vectorise the loop; results are unchanged.
_CFLAGS = ["-O3", "-fopenmp", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"]
_LDFLAGS = ["-fopenmp"]


def source_hash() -> str:
    """Short hex SHA-256 of the kernel sources, their location and the build flags (keys the
    build folder). The location counts because torch's JIT build files name the sources by
    absolute path: two checkouts sharing one folder would rebuild it each time the other ran."""
    h = hashlib.sha256()
    for src in SOURCES:
        h.update(str(src.resolve()).encode())
        h.update(src.read_bytes())
    h.update(" ".join(_CFLAGS + _LDFLAGS).encode())
    return h.hexdigest()[:12]


def build_dir() -> Path:
    """Where the extension is built and cached (created on demand).

    One folder per source hash (`<EXT_NAME>-<source_hash()>`): an edited source builds into a
    new folder and never replaces a .so that a running process has loaded.
    """
    # the Python and torch versions are part of the path under TORCH_EXTENSIONS_DIR too: a .so
    # built against one torch does not load into another, and two torch releases' build locks
    # differ (a lock file that one leaves behind makes the other wait for ever)
    tag = f"py{sys.version_info.major}{sys.version_info.minor}-torch{torch.__version__}"
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    base = Path(root) if root else Path.home() / ".cache" / "patchflow" / "torch_extensions"
    path = base / tag / f"{EXT_NAME}-{source_hash()}"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _ensure_ninja_on_path() -> None:
    """torch's JIT builder runs `ninja` from PATH; a venv used without activation lacks it."""
    if shutil.which("ninja"):
        return
    candidates = [Path(sys.executable).parent]
    try:
        import ninja  # the PyPI package ships the binary

        candidates.insert(0, Path(ninja.BIN_DIR))
    except Exception:  # noqa: BLE001 - optional
        pass
    for c in candidates:
        if (c / "ninja").exists():
            os.environ["PATH"] = f"{c}{os.pathsep}{os.environ.get('PATH', '')}"
            return


# torch's build lock ("lock" in the build folder) has no timeout: a process killed mid-build
# (a retried Ray worker, the OOM killer) leaves it behind and every later load waits forever.
# No build takes this long, even on a loaded 2-core machine (seen here: under 7 minutes).
STALE_BUILD_LOCK_S = 15 * 60


def _remove_stale_build_lock(where: Path) -> None:
    lock = where / "lock"
    try:
        age = time.time() - lock.stat().st_mtime
    except FileNotFoundError:
        return
    if age > STALE_BUILD_LOCK_S:
        log.warning("removing a stale kernel build lock (%.0f s old) at %s", age, lock)
        try:
            lock.unlink()
        except FileNotFoundError:
            pass


def load_extension():
    """The compiled module, building it on first use; None (reason in `load_error()`) when the
    build or load fails. Thread-safe; the result, failure included, is cached per process."""
    global _ext, _error, _build_seconds
    if _ext is not None or _error is not None:
        return _ext
    with _lock:
        if _ext is not None or _error is not None:
            return _ext
        if os.environ.get("PATCHFLOW_NO_CPU_EXTENSION", "") not in ("", "0"):
            _error = "disabled by PATCHFLOW_NO_CPU_EXTENSION"
            log.warning("fused CPU kernel unavailable: %s", _error)
            return None
        t0 = time.perf_counter()
        try:
            _ensure_ninja_on_path()
            from torch.utils.cpp_extension import load

            where = build_dir()
            _remove_stale_build_lock(where)
            if not (where / f"{EXT_NAME}.so").is_file():
                print(
                    "patchflow: compiling patchflow's C++ kernels (first use on this machine, "
                    f"~1 min) into {where} ...",
                    file=sys.stderr, flush=True,
                )
                log.info("building the fused CPU kernel into %s", where)
            _ext = load(
                name=EXT_NAME,
                sources=[str(s) for s in SOURCES],
                extra_cflags=list(_CFLAGS),
                extra_ldflags=list(_LDFLAGS),
                build_directory=str(where),
                verbose=False,
            )
            _build_seconds = time.perf_counter() - t0
            log.info("fused CPU kernel loaded in %.1f s (build dir %s)", _build_seconds, build_dir())
        except Exception as exc:  # noqa: BLE001 - any build/load failure means "use the plain path"
            _error = f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc).strip() else ''}"
            log.warning("fused CPU kernel unavailable, using the plain PyTorch path: %s", _error)
            _ext = None
        return _ext


def load_error() -> str | None:
    """Why the extension is unavailable (None when it loaded or was not tried yet)."""
    return _error


def load_seconds() -> float | None:
    """Seconds the first `load_extension()` of this process took (build or cache hit)."""
    return _build_seconds


# ---------------------------------------------------------------------------------------------
# argument preparation shared with the Triton path


def check_no_grad(*tensors: Tensor) -> None:
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        raise RuntimeError(
            "the fused supporting-pixel kernels are forward-only; call the plain path "
            "(pipeline.scoring) for inputs that require grad"
        )


def check_groups(ref_feat: Tensor, groups) -> tuple[int, int, int, int]:
    """(C, H, W, G) of (C, H, W) reference features (shapes checked by `check_support_args`)
    after checking G | C."""
    c, h, w = ref_feat.shape
    g = int(groups)
    if g < 1 or c % g:
        raise ValueError(f"groups={g} must divide C={c}")
    return c, h, w, g


def check_images(ref_img: Tensor, src_img: Tensor) -> tuple[int, int]:
    """Validate (1, H, W) reference and (S, 1, Hs, Ws) source intensities; returns (H, W)."""
    check_shape(ref_img, ["1", "H", "W"], "ref_img")
    check_shape(src_img, ["S", "1", "Hs", "Ws"], "src_img")
    return int(ref_img.shape[1]), int(ref_img.shape[2])


def _slot_tensor(slots, weights, offsets, hw) -> Tensor:
    """Validated int32 (J, H, W) slots (compact supports), or an empty tensor for none."""
    if slots is None:
        return torch.empty(0, dtype=torch.int32)
    h, w = hw
    if slots.dim() != 3 or tuple(slots.shape[1:]) != (h, w) or slots.dtype.is_floating_point:
        raise ValueError(f"slots must be an integer (J, {h}, {w}) tensor, got {slots.dtype} {tuple(slots.shape)}")
    if tuple(weights.shape) != tuple(slots.shape):
        raise ValueError(f"with slots, weights must be {tuple(slots.shape)}, got {tuple(weights.shape)}")
    if slots.numel() and (int(slots.min()) < 0 or int(slots.max()) >= offsets.shape[0]):
        raise ValueError(f"slot indices must lie in [0, {offsets.shape[0]})")
    return slots.detach().to(torch.int32).contiguous()


def source_geometry(K_ref: Tensor, K_src: Tensor, src_T_ref: Tensor, dtype: torch.dtype):
    """(K_ref^-1 flat (9,), geo (S, 12)): per source A = K_src R K_ref^-1 (row-major) and
    b = K_src t, computed in float64 and cast to `dtype`, on the inputs' device."""
    Kr = K_ref.detach().to(torch.float64)
    Kinv = torch.linalg.inv(Kr)
    Ks = K_src.detach().to(torch.float64)
    T = src_T_ref.detach().to(torch.float64)
    A = Ks @ T[:, :3, :3] @ Kinv
    b = (Ks @ T[:, :3, 3:4])[..., 0]
    geo = torch.cat([A.reshape(-1, 9), b], dim=1)
    return Kinv.reshape(9).to(dtype).contiguous(), geo.to(dtype).contiguous()


def _float_dtype(*tensors: Tensor) -> torch.dtype:
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


# ---------------------------------------------------------------------------------------------
# public wrappers (CPU tensors)


def _correlation_prologue(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, groups,
                          slots):
    """The loaded extension, the validated (H, W, G) of a correlation call and its slot tensor."""
    ext = load_extension()
    if ext is None:
        raise RuntimeError(f"fused CPU kernel unavailable: {_error}")
    check_no_grad(ref_feat, src_feat, depth, normal, weights)
    check_support_args(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets,
                       weights if slots is None else None)
    _, h, w, groups = check_groups(ref_feat, groups)
    return ext, h, w, groups, _slot_tensor(slots, weights, offsets, (h, w))


def support_correlation(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, groups,
                        slots=None):
    """Fused `pipeline.scoring.support_correlation` on CPU tensors (same semantics).

    ref_feat: (C, H, W) reference features; src_feat: (S, C, Hs, Ws); depth: (N, H, W) candidate
    reference depths; normal: (N, 3, H, W) reference frame; K_ref (3, 3); K_src (S, 3, 3);
    src_T_ref (S, 4, 4); offsets (Q, 2) int64 (dx, dy); weights (Q, H, W); groups G | C.
    Returns (S, N, G, H, W) in float32 (float64 when any float input is float64).
    Computes in that dtype with accumulators of that dtype; forward only.
    slots: optional (J, H, W) indices into offsets with weights (J, H, W): compact supports as in
    `support_ncc` (the dense result up to the order of the weighted sum; J samples warped per
    pixel instead of Q).
    """
    ext, h, w, groups, slot_t = _correlation_prologue(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref,
                                                      offsets, weights, groups, slots)
    dt = _float_dtype(ref_feat, src_feat, depth, normal, weights)
    kinv, geo = source_geometry(K_ref, K_src, src_T_ref, dt)
    n_src = src_feat.shape[0]
    with torch.no_grad():
        ref = ref_feat.detach().to(dt).permute(1, 2, 0).contiguous()  # H x W x C
        dep = depth.detach().to(dt).contiguous()
        nrm = normal.detach().to(dt).contiguous()
        off = offsets.detach().to(torch.int64).contiguous()
        wts = weights.detach().to(dt).contiguous()
        out = torch.empty(n_src, depth.shape[0], groups, h, w, dtype=dt)
        # one source at a time: only one channel-last source copy is alive (memory)
        for s in range(n_src):
            src = src_feat[s : s + 1].detach().to(dt).permute(0, 2, 3, 1).contiguous()  # 1 x Hs x Ws x C
            ext.support_correlation(ref, src, dep, nrm, kinv, geo[s : s + 1].contiguous(), off, wts, slot_t, groups,
                                    MIN_Z, out[s : s + 1])
    return out


def _check_view(view, hw, num_src) -> Tensor:
    """Validated int32 (J, H, W) per-pixel source indices."""
    h, w = hw
    if view.dim() != 3 or tuple(view.shape[1:]) != (h, w) or view.dtype.is_floating_point:
        raise ValueError(f"view must be an integer (J, {h}, {w}) tensor, got {view.dtype} {tuple(view.shape)}")
    if view.numel() and (int(view.min()) < 0 or int(view.max()) >= num_src):
        raise ValueError(f"view indices must lie in [0, {num_src})")
    return view.detach().to(torch.int32).contiguous()


def support_correlation_selected(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref, offsets, weights,
                                 groups, view, slots=None):
    """Fused `support_correlation` through per-pixel sources: (J, N, G, H, W) correlations of
    every candidate against the per-pixel selected sources view (J, H, W) only; out[j, n, :, p]
    equals support_correlation(...)[view[j, p], n, :, p]. slots: compact supports as in
    `support_correlation`. Forward only. All sources are held channel-last at once
    (S x Hs x Ws x C)."""
    ext, h, w, groups, slot_t = _correlation_prologue(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref,
                                                      offsets, weights, groups, slots)
    view_t = _check_view(view, (h, w), src_feat.shape[0])
    dt = _float_dtype(ref_feat, src_feat, depth, normal, weights)
    kinv, geo = source_geometry(K_ref, K_src, src_T_ref, dt)
    with torch.no_grad():
        return ext.support_correlation_selected(
            ref_feat.detach().to(dt).permute(1, 2, 0).contiguous(),
            src_feat.detach().to(dt).permute(0, 2, 3, 1).contiguous(),
            depth.detach().to(dt).contiguous(),
            normal.detach().to(dt).contiguous(),
            kinv,
            geo,
            offsets.detach().to(torch.int64).contiguous(),
            weights.detach().to(dt).contiguous(),
            view_t,
            slot_t,
            groups,
            MIN_Z,
        )


def support_ncc(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, slots=None):
    """Fused `pipeline.scoring.support_ncc` on CPU tensors (same semantics and constants).

    ref_img: (1, H, W) reference intensity in [0, 1]; src_img: (S, 1, Hs, Ws); depth (N, H, W);
    normal (N, 3, H, W) reference frame; K_ref (3, 3); K_src (S, 3, 3); src_T_ref (S, 4, 4);
    offsets (Q, 2) int64; weights (Q, H, W) >= 0. Returns (S, N, H, W) weighted NCC in [-1, 1],
    NCC_INVALID where invalid; float32 (float64 when any float input is float64). Samples are
    warped in that dtype; the weighted moments are accumulated in float64 in the plain path's
    order (float32 single-pass variances cancel badly on flat patches). Forward only.
    slots: optional (J, H, W) indices into offsets with weights (J, H, W): compact supports,
    the same result as the dense (Q, H, W) weights that scatter them (`scoring.dense_weights`),
    warping J samples per pixel instead of Q (adaptive sampling at inference).
    """
    return _ncc(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, None, slots)


def support_ncc_selected(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, view,
                         slots=None):
    """Fused `support_ncc` through per-pixel sources: the weighted NCC of every candidate against
    per-pixel selected sources only. view: (J, H, W) integer source indices in [0, S). Returns
    (J, N, H, W); out[j, n, p] equals support_ncc(...)[view[j, p], n, p]. slots: compact supports
    as in `support_ncc`. Forward only."""
    return _ncc(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, view, slots)


def _ncc(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets, weights, view, slots):
    """Validate, convert and call the extension's support_ncc (view None) or
    support_ncc_selected."""
    ext = load_extension()
    if ext is None:
        raise RuntimeError(f"fused CPU kernel unavailable: {_error}")
    check_no_grad(ref_img, src_img, depth, normal, weights)
    h, w = check_images(ref_img, src_img)
    num_src = src_img.shape[0]
    check_support_args(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets,
                       weights if slots is None else None)
    slot_t = _slot_tensor(slots, weights, offsets, (h, w))
    view_t = None if view is None else _check_view(view, (h, w), num_src)
    dt = _float_dtype(ref_img, src_img, depth, normal, weights)
    kinv, geo = source_geometry(K_ref, K_src, src_T_ref, dt)
    with torch.no_grad():
        args = [
            ref_img.detach().to(dt)[0].contiguous(),
            src_img.detach().to(dt)[:, 0].contiguous(),
            depth.detach().to(dt).contiguous(),
            normal.detach().to(dt).contiguous(),
            kinv,
            geo,
            offsets.detach().to(torch.int64).contiguous(),
            weights.detach().to(dt).contiguous(),
        ]
        consts = (MIN_Z, float(NCC_MIN_VAR), float(NCC_MIN_WEIGHT_FRACTION), float(NCC_INVALID))
        if view_t is None:
            return ext.support_ncc(*args, slot_t, *consts)
        return ext.support_ncc_selected(*args, view_t, slot_t, *consts)


def reprojection_error(
    depth, K_ref, K_src, src_T_ref, src_depth, K_src_map=None, mode="nearest", invalid_value=float("inf")
):
    """Fused `pipeline.geometry.reprojection_error` on CPU tensors (same arguments, semantics and
    result (S, N, H, W)): forward-backward reprojection error of candidate reference depths
    (N, H, W) through source depth maps src_depth (S, Hm, Wm) (0 = invalid), `mode` 'nearest'
    (round half to even, like torch.round) or 'bilinear'. Computed in float32 (float64 when
    depth or src_depth is float64); per-source matrices in float64, cast. Forward only.
    """
    ext, args = _reprojection_args(depth, K_ref, K_src, src_T_ref, src_depth, K_src_map, mode)
    with torch.no_grad():
        return ext.reprojection_error(*args, 0 if mode == "nearest" else 1, MIN_Z, float(invalid_value))


def reprojection_error_selected(
    depth, K_ref, K_src, src_T_ref, src_depth, view, K_src_map=None, mode="nearest", invalid_value=float("inf")
):
    """`reprojection_error` through per-pixel selected sources only: view (J, H, W) integer
    source indices in [0, S); returns (J, N, H, W), out[j, n, p] = reprojection_error(...)[view[j, p], n, p]."""
    ext, args = _reprojection_args(depth, K_ref, K_src, src_T_ref, src_depth, K_src_map, mode)
    view_t = _check_view(view, tuple(depth.shape[1:]), src_depth.shape[0])
    with torch.no_grad():
        return ext.reprojection_error_selected(*args, view_t, 0 if mode == "nearest" else 1, MIN_Z,
                                               float(invalid_value))


def _reprojection_args(depth, K_ref, K_src, src_T_ref, src_depth, K_src_map, mode):
    """The loaded extension and its (depth, kref, geo, src_depth) arguments, validated."""
    ext = load_extension()
    if ext is None:
        raise RuntimeError(f"fused CPU kernel unavailable: {_error}")
    check_no_grad(depth, src_depth)
    d: dict[str, int] = {}
    check_shape(depth, ["N", "H", "W"], "depth", d)
    check_shape(src_depth, ["S", "Hm", "Wm"], "src_depth", d)
    check_shape(K_ref, ["3", "3"], "K_ref", d)
    check_shape(K_src, ["S", "3", "3"], "K_src", d)
    check_shape(src_T_ref, ["S", "4", "4"], "src_T_ref", d)
    S = src_depth.shape[0]
    if mode not in ("nearest", "bilinear"):
        raise ValueError(f"unknown sampling mode {mode!r}")
    dt = _float_dtype(depth, src_depth)
    f64 = torch.float64
    Kr = K_ref.detach().to(f64)
    Ks = K_src.detach().to(f64)
    T = src_T_ref.detach().to(f64)
    Kmap = Ks if K_src_map is None else K_src_map.detach().to(f64)
    A = Kmap @ torch.linalg.inv(Ks)
    Tb = torch.linalg.inv(T)
    geo = torch.cat(
        [
            Ks.reshape(S, 9),
            torch.linalg.inv(Ks).reshape(S, 9),
            T[:, :3, :3].reshape(S, 9),
            T[:, :3, 3],
            Tb[:, :3, :3].reshape(S, 9),
            Tb[:, :3, 3],
            A[:, :2, :2].reshape(S, 4),
            A[:, :2, 2],
        ],
        dim=1,
    )
    kref = torch.cat([Kr.reshape(9), torch.linalg.inv(Kr).reshape(9)])
    args = (depth.detach().to(dt).contiguous(), kref.to(dt).contiguous(), geo.to(dt).contiguous(),
            src_depth.detach().to(dt).contiguous())
    return ext, args
