"""Fused supporting-pixel kernels: the engine asks here for a faster implementation of
`pipeline.scoring.support_correlation` / `support_ncc` (and, on CPU, of
`pipeline.geometry.reprojection_error`) and falls back to the plain path on None.

Owns selection only: C++/OpenMP extension for CPU tensors (`cpu.py`, JIT-built once per machine),
Triton for CUDA tensors (`triton_kernels.py`, when `triton` imports). Both return the plain
path's results (same warp, masks and constants; equal up to float rounding) without
materialising the views x candidates x supporting pixels x channels warped tensor.

Forward only: the returned callables raise RuntimeError when grad mode is on and an input
requires grad, so training (REINFORCE through the scores) must call the plain path; inference
under `torch.no_grad()` or with plain tensors is fine. Unavailability (no compiler, no ninja, no
triton, `PATCHFLOW_NO_CPU_EXTENSION=1`) is logged once per kind and device type.
"""
from __future__ import annotations

import logging
from collections.abc import Callable

import torch

log = logging.getLogger(__name__)

_logged: set[tuple[str, str]] = set()


def _device_type(device) -> str:
    if isinstance(device, torch.Tensor):
        return device.device.type
    return torch.device(device).type


def _note(kind: str, dtype: str, reason: str) -> None:
    if (kind, dtype) not in _logged:
        _logged.add((kind, dtype))
        log.warning("fused %s kernel unavailable on %s, using the plain path: %s", kind, dtype, reason)


def unavailable_reason(device) -> str | None:
    """Why no fused kernel exists for `device` (None when one does). Builds/loads on first call."""
    dt = _device_type(device)
    if dt == "cpu":
        from . import cpu

        return None if cpu.load_extension() is not None else (cpu.load_error() or "unknown")
    if dt == "cuda":
        from . import triton_kernels

        return triton_kernels.unavailable_reason()
    return f"no fused kernel for device type {dt!r}"


def _get(kind: str, device) -> Callable | None:
    dt = _device_type(device)
    reason = unavailable_reason(device)
    if reason is not None:
        _note(kind, dt, reason)
        return None
    if dt == "cpu":
        from . import cpu as mod
    else:
        from . import triton_kernels as mod
    return getattr(mod, kind)


def get_support_correlation(device) -> Callable | None:
    """Fused `support_correlation(ref_feat, src_feat, depth, normal, K_ref, K_src, src_T_ref,
    offsets, weights, groups) -> (S, N, G, H, W)` for tensors on `device` (str, torch.device or a
    tensor), or None when no fused kernel can be built/loaded there (reason logged once)."""
    return _get("support_correlation", device)


def get_support_ncc(device) -> Callable | None:
    """Fused `support_ncc(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref, offsets,
    weights) -> (S, N, H, W)` for tensors on `device`, or None (reason logged once)."""
    return _get("support_ncc", device)


def get_support_correlation_selected(device) -> Callable | None:
    """Fused `support_correlation_selected(ref_feat, src_feat, depth, normal, K_ref, K_src,
    src_T_ref, offsets, weights, groups, view) -> (J, N, G, H, W)` for CPU tensors, or None (on
    CUDA the engine gathers from the full fused result)."""
    if _device_type(device) != "cpu":
        return None
    return _get("support_correlation_selected", device)


def get_support_ncc_selected(device) -> Callable | None:
    """Fused `support_ncc_selected(ref_img, src_img, depth, normal, K_ref, K_src, src_T_ref,
    offsets, weights, view) -> (J, N, H, W)` (NCC against per-pixel selected sources only) for
    CPU tensors, or None (on CUDA the engine gathers from the full fused result)."""
    if _device_type(device) != "cpu":
        return None
    return _get("support_ncc_selected", device)


def get_reprojection_error(device) -> Callable | None:
    """Fused `pipeline.geometry.reprojection_error(depth, K_ref, K_src, src_T_ref, src_depth,
    K_src_map=None, mode="nearest", invalid_value=inf) -> (S, N, H, W)` for CPU tensors (the
    geometric-consistency hotspot of the CPU engine), or None (no CUDA version: the plain path
    is already fast there)."""
    if _device_type(device) != "cpu":
        return None
    return _get("reprojection_error", device)


def get_reprojection_error_selected(device) -> Callable | None:
    """Fused `reprojection_error_selected(depth, K_ref, K_src, src_T_ref, src_depth, view,
    K_src_map=None, mode="nearest", invalid_value=inf) -> (J, N, H, W)` for CPU tensors, or None."""
    if _device_type(device) != "cpu":
        return None
    return _get("reprojection_error_selected", device)


__all__ = [
    "get_support_correlation",
    "get_support_correlation_selected",
    "get_support_ncc",
    "get_support_ncc_selected",
    "get_reprojection_error",
    "get_reprojection_error_selected",
    "unavailable_reason",
]
