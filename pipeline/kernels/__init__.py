"""Fused supporting-pixel kernels: faster implementations of `pipeline.scoring.support_correlation`
/ `support_ncc` and, on CPU, of `pipeline.geometry.reprojection_error`, looked up by name.

Owns the lookup only (`lookup`, `unavailable_reason`); which implementation a stage uses is
decided, and logged, by `pipeline.scorers.make_scorer`. C++/OpenMP extension for CPU tensors
(`cpu.py`, JIT-built once per machine), Triton for CUDA tensors (`triton_kernels.py`, when
`triton` imports). Both return the plain path's results (same warp, masks and constants; equal up
to float rounding) without materialising the views x candidates x supporting pixels x channels
warped tensor. This package never imports `pipeline.scoring` (shared constants live in
`pipeline.geometry`).

Forward only: the kernels raise RuntimeError when grad mode is on and an input requires grad,
so training (REINFORCE through the scores) must call the plain path; inference under
`torch.no_grad()` or with plain tensors is fine.
"""
from __future__ import annotations

from collections.abc import Callable

import torch

#: the fused kernels per device type (the plain path is the only implementation elsewhere):
#: full-result kernels and, on CPU, kernels through per-pixel selected sources
KERNELS: dict[str, tuple[str, ...]] = {
    "cpu": (
        "support_correlation",
        "support_correlation_selected",
        "support_ncc",
        "support_ncc_selected",
        "reprojection_error",
        "reprojection_error_selected",
    ),
    "cuda": ("support_correlation", "support_ncc"),
}


class KernelUnavailable(RuntimeError):
    """A fused kernel exists for this device type but cannot be built or loaded here."""


def device_type(device) -> str:
    """The device type ("cpu", "cuda", ...) of `device` (str, torch.device or a tensor)."""
    if isinstance(device, torch.Tensor):
        return device.device.type
    return torch.device(device).type


def unavailable_reason(device) -> str | None:
    """Why no fused kernel can run on `device` (None when they can). Builds/loads on first call."""
    dt = device_type(device)
    if dt == "cpu":
        from . import cpu

        return None if cpu.load_extension() is not None else (cpu.load_error() or "unknown")
    if dt == "cuda":
        from . import triton_kernels

        return triton_kernels.unavailable_reason()
    return f"no fused kernel for device type {dt!r}"


def lookup(name: str, device) -> Callable | None:
    """The fused kernel `name` (one of `KERNELS`, same arguments and result as the plain
    function it replaces) for tensors on `device` (str, torch.device or a tensor).

    None when patchflow has no such kernel for that device type (the plain path is the
    implementation there); raises KernelUnavailable(reason) when it has one that cannot be built
    or loaded on this machine (no compiler, no ninja, no triton, `PATCHFLOW_NO_CPU_EXTENSION=1`).
    """
    dt = device_type(device)
    if name not in KERNELS.get(dt, ()):
        return None
    reason = unavailable_reason(device)
    if reason is not None:
        raise KernelUnavailable(reason)
    if dt == "cpu":
        from . import cpu as mod
    else:
        from . import triton_kernels as mod
    return getattr(mod, name)


__all__ = ["KERNELS", "KernelUnavailable", "device_type", "lookup", "unavailable_reason"]
