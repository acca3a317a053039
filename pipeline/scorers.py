"""Scorers: one interface over the engine's per-candidate measurements (supporting-pixel
correlation of learned features, weighted NCC of intensities, forward-backward reprojection
error), each in a plain-PyTorch and a fused (C++/OpenMP on CPU, Triton on CUDA) flavour.

Owns the `Scorer` protocol, the value types its calls take (`WarpGeometry`, `Planes`,
`Support`, and the per-stage inputs `PhotometricInputs` / `SourceDepths`) and `make_scorer`,
which picks the implementation once per stage and logs the choice and why (a WARNING when
`fused_kernel='auto'` falls back because a fused kernel cannot be built or loaded). The maths
lives in `pipeline.scoring` / `pipeline.geometry` (plain) and `pipeline.kernels` (fused, same
results up to float rounding); this module only routes arguments and must not change a result.
Adding a scorer: write its plain function, optionally register fused kernels in
`pipeline.kernels.KERNELS`, and add one `_Kind` entry below. Pure tensor code, no I/O.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from . import kernels
from .checks import check_shape
from .geometry import reprojection_error
from .scoring import dense_weights, support_correlation, support_ncc

log = logging.getLogger(__name__)

#: (kind, device type, reason) of the `auto` fallbacks already warned about in this process
_warned: set[tuple[str, str, str]] = set()


# ---------------------------------------------------------------------------------------------
# value types


@dataclass(frozen=True, eq=False)
class WarpGeometry:
    """Cameras of one reference view and its S sources.

    K_ref: (3, 3) reference intrinsics at the reference working size (H, W); K_src: (S, 3, 3)
    source intrinsics at the source size (Hs, Ws); src_T_ref: (S, 4, 4) maps reference-camera
    points to source-camera points.
    """

    K_ref: Tensor
    K_src: Tensor
    src_T_ref: Tensor

    def __post_init__(self):
        d: dict[str, int] = {}
        check_shape(self.K_ref, ["3", "3"], "K_ref", d)
        check_shape(self.K_src, ["S", "3", "3"], "K_src", d)
        check_shape(self.src_T_ref, ["S", "4", "4"], "src_T_ref", d)

    @property
    def num_sources(self) -> int:
        return int(self.K_src.shape[0])

    def source(self, s: int) -> "WarpGeometry":
        """The geometry of source s alone (S = 1)."""
        return WarpGeometry(self.K_ref, self.K_src[s : s + 1], self.src_T_ref[s : s + 1])


@dataclass(frozen=True, eq=False)
class Planes:
    """N candidate planes per reference pixel: depth (N, H, W) reference z (scene units) and
    unit normal (N, 3, H, W) in the reference frame (None where a scorer needs depth only)."""

    depth: Tensor
    normal: Tensor | None = None


@dataclass(frozen=True, eq=False)
class Support:
    """Supporting pixels of every reference pixel: offsets (Q, 2) int64 (dx, dy) and either
    dense weights (Q, H, W) >= 0 (slots None) or compact ones: slots (J, H, W) int64 indices
    into offsets with their weights (J, H, W) (adaptive sampling: `scoring.adaptive_support_slots`).
    Both describe the same thing; `dense_weights` scatters compact ones (zeros elsewhere)."""

    offsets: Tensor
    weights: Tensor
    slots: Tensor | None = None

    def __post_init__(self):
        d: dict[str, int] = {}
        check_shape(self.offsets, ["Q", "2"], "offsets", d)
        if self.slots is None:
            check_shape(self.weights, ["Q", "H", "W"], "weights", d)
        else:
            check_shape(self.slots, ["J", "H", "W"], "slots", d)
            check_shape(self.weights, ["J", "H", "W"], "weights (with slots)", d)

    @property
    def compact(self) -> bool:
        return self.slots is not None

    @cached_property
    def dense_weights(self) -> Tensor:
        """(Q, H, W) weights (computed once per Support)."""
        if self.slots is None:
            return self.weights
        return dense_weights(self.slots, self.weights, self.offsets.shape[0])


@dataclass(frozen=True, eq=False)
class PhotometricInputs:
    """What a photometric scorer compares at one stage: ref (C, H, W) and src (S, C, Hs, Ws),
    learned features (correlation, C % groups == 0) or intensities in [0, 1] (ncc, C = 1)."""

    ref: Tensor
    src: Tensor
    geometry: WarpGeometry
    groups: int = 1

    def __post_init__(self):
        d = {"S": self.geometry.num_sources}
        check_shape(self.ref, ["C", "H", "W"], "ref", d)
        check_shape(self.src, ["S", "C", "Hs", "Ws"], "src", d)


@dataclass(frozen=True, eq=False)
class SourceDepths:
    """What the reprojection scorer checks against: per source its previous-stage depth map
    maps[s] (Hm, Wm) (0 = invalid; None: no map, every error is `invalid_value`) with the
    intrinsics K_maps[s] (3, 3) at that map's size; `mode` 'nearest' or 'bilinear' sampling;
    invalid_value for errors that cannot be measured."""

    geometry: WarpGeometry
    maps: tuple[Tensor | None, ...]
    K_maps: tuple[Tensor | None, ...]
    mode: str = "nearest"
    invalid_value: float = float("inf")

    def __post_init__(self):
        if len(self.maps) != self.geometry.num_sources or len(self.K_maps) != len(self.maps):
            raise ValueError(f"SourceDepths needs one map and one K_map per source ({self.geometry.num_sources}), "
                             f"got {len(self.maps)} and {len(self.K_maps)}")

    @cached_property
    def stacked(self) -> tuple[Tensor, Tensor] | None:
        """(maps (S, Hm, Wm), K_maps (S, 3, 3)), or None when a map is missing or the sizes differ."""
        ok = (all(m is not None for m in self.maps) and all(k is not None for k in self.K_maps)
              and len({tuple(m.shape) for m in self.maps}) == 1)
        return (torch.stack(list(self.maps)), torch.stack(list(self.K_maps))) if ok else None


# ---------------------------------------------------------------------------------------------
# the interface


@runtime_checkable
class Scorer(Protocol):
    """One measurement of candidate planes against the source views of one stage.

    full(planes, support) -> (S, N, H, W) per source and candidate (correlation: (S, N, G, H, W),
    one value per channel group); selected(planes, support, views) with views (k, H, W) integer
    source indices -> (k, N, H, W) (correlation (k, N, G, H, W)), out[j, n, p] =
    full(...)[views[j, p], n, p]. `kind` names the measurement, `implementation` the flavour
    ('plain', 'fused-cpu', 'fused-cuda'), `reason` why make_scorer chose it.
    """

    kind: str
    implementation: str
    reason: str

    def full(self, planes: Planes, support: Support | None = None) -> Tensor: ...

    def selected(self, planes: Planes, support: Support | None, views: Tensor) -> Tensor: ...


def gather_views(x: Tensor, views: Tensor) -> Tensor:
    """x (S, N, ..., H, W) per source -> (k, N, ..., H, W) at per-pixel sources views (k, H, W)."""
    k, h, w = views.shape
    idx = views.long().reshape(k, *([1] * (x.dim() - 3)), h, w).expand(k, *x.shape[1:])
    return x.gather(0, idx)


class _Base:
    kind = ""

    def __init__(self, inputs, implementation: str, reason: str, full: Callable, selected: Callable | None = None):
        self.inputs = inputs
        self.implementation = implementation
        self.reason = reason
        self._full = full
        self._selected = selected

    def __repr__(self) -> str:
        return f"<{self.kind} scorer: {self.implementation} ({self.reason})>"


class _PhotometricScorer(_Base):
    """A supporting-pixel scorer over `PhotometricInputs`: the kernel takes (ref, src, depth,
    normal, K_ref, K_src, src_T_ref, offsets, weights, *`_tail()`[, views]). Compact supports
    are passed as such (weights (J, H, W) and slots=) to kernels that take them (`compact`:
    warp only the kept samples); other implementations get the dense (Q, H, W) weights."""

    def __init__(self, *args, compact: bool = False, **kw):
        super().__init__(*args, **kw)
        self.compact = compact

    def _tail(self) -> tuple:
        """The kernel's arguments after the weights (before the views)."""
        return ()

    def _args(self, planes: Planes, support: Support) -> tuple[tuple, dict]:
        i, g = self.inputs, self.inputs.geometry
        head = (i.ref, i.src, planes.depth, planes.normal, g.K_ref, g.K_src, g.src_T_ref, support.offsets)
        if self.compact and support.compact:
            return head + (support.weights, *self._tail()), {"slots": support.slots}
        return head + (support.dense_weights, *self._tail()), {}

    def full(self, planes: Planes, support: Support | None = None) -> Tensor:
        args, kw = self._args(planes, support)
        return self._full(*args, **kw)

    def selected(self, planes: Planes, support: Support | None, views: Tensor) -> Tensor:
        if self._selected is None:
            return gather_views(self.full(planes, support), views)
        args, kw = self._args(planes, support)
        return self._selected(*args, views, **kw)


class CorrelationScorer(_PhotometricScorer):
    """Group-wise supporting-pixel correlation (`scoring.support_correlation`) of learned
    features (`inputs.groups` groups)."""

    kind = "correlation"

    def _tail(self) -> tuple:
        return (self.inputs.groups,)


class NCCScorer(_PhotometricScorer):
    """Weighted NCC over the supporting pixels (`scoring.support_ncc`)."""

    kind = "ncc"


class ReprojectionScorer(_Base):
    """Forward-backward reprojection error (`geometry.reprojection_error`) of candidate depths
    through the sources' previous-stage depth maps (`SourceDepths`); support is ignored. A
    source without a map gives `invalid_value` everywhere."""

    kind = "reprojection"

    def full(self, planes: Planes, support: Support | None = None) -> Tensor:
        i, depth = self.inputs, planes.depth
        out = []
        for s, (m, Km) in enumerate(zip(i.maps, i.K_maps)):
            if m is None:
                out.append(torch.full_like(depth, i.invalid_value))
                continue
            g = i.geometry.source(s)
            out.append(self._full(depth, g.K_ref, g.K_src, g.src_T_ref, m[None], K_src_map=Km[None], mode=i.mode,
                                  invalid_value=i.invalid_value)[0])
        return torch.stack(out)

    def selected(self, planes: Planes, support: Support | None, views: Tensor) -> Tensor:
        i = self.inputs
        stacked = i.stacked if self._selected is not None else None
        if stacked is None:
            return gather_views(self.full(planes, support), views)
        g = i.geometry
        return self._selected(planes.depth, g.K_ref, g.K_src, g.src_T_ref, stacked[0], views, K_src_map=stacked[1],
                              mode=i.mode, invalid_value=i.invalid_value)


@dataclass(frozen=True)
class _Kind:
    cls: type
    inputs: type
    plain: Callable
    fused: tuple[str, str]  # kernel names in `pipeline.kernels.KERNELS`: full, through selected sources
    compact: bool = False  # the CPU kernels take compact supports


KINDS: dict[str, _Kind] = {
    "correlation": _Kind(CorrelationScorer, PhotometricInputs, support_correlation,
                         ("support_correlation", "support_correlation_selected"), compact=True),
    "ncc": _Kind(NCCScorer, PhotometricInputs, support_ncc, ("support_ncc", "support_ncc_selected"), compact=True),
    "reprojection": _Kind(ReprojectionScorer, SourceDepths, reprojection_error,
                          ("reprojection_error", "reprojection_error_selected")),
}


def _default_kind(options, inputs) -> str:
    if isinstance(inputs, SourceDepths):
        return "reprojection"
    return "correlation" if options.scorer == "learned" else "ncc"


def make_scorer(options, device, needs_grad: bool, inputs, kind: str | None = None) -> Scorer:
    """The scorer of one stage, plain or fused, chosen once and logged (DEBUG; WARNING when
    'auto' falls back because the fused kernel cannot be built or loaded).

    options: anything with `fused_kernel` ('auto', 'on', 'off'; `PatchMatchOptions`) and, when
    kind is None, `scorer` ('learned' -> 'correlation', 'ncc' -> 'ncc'); device: where the
    tensors live (str, torch.device or a tensor); needs_grad: the results must carry gradients
    (the fused kernels are forward-only); inputs: `PhotometricInputs` (correlation, ncc) or
    `SourceDepths` (reprojection; kind then defaults to 'reprojection').
    Fused where options allow, no gradient is needed and a kernel exists for the device type
    (CPU: all three kinds, full and through selected sources; CUDA: correlation and ncc, the
    selected views gathered from the full result); 'on' raises RuntimeError when that kernel
    cannot be built or loaded, 'auto' warns and uses the plain path.
    """
    kind = kind or _default_kind(options, inputs)
    if kind not in KINDS:
        raise ValueError(f"unknown scorer kind {kind!r} (known: {sorted(KINDS)})")
    spec = KINDS[kind]
    if not isinstance(inputs, spec.inputs):
        raise TypeError(f"the {kind} scorer takes {spec.inputs.__name__}, got {type(inputs).__name__}")
    mode = options.fused_kernel
    dt = kernels.device_type(device)
    full = selected = None
    if mode == "off":
        reason = "fused_kernel='off'"
    elif needs_grad:
        reason = "gradients needed (the fused kernels are forward-only)"
    else:
        try:
            full = kernels.lookup(spec.fused[0], device)
            selected = kernels.lookup(spec.fused[1], device) if full is not None else None
            reason = f"fused_kernel={mode!r}" if full is not None else f"no fused {kind} kernel for {dt}"
        except Exception as exc:  # noqa: BLE001 - KernelUnavailable or a failing build/load
            why = str(exc) or type(exc).__name__
            if mode == "on":
                raise RuntimeError(f"fused_kernel='on' but the fused {kind} kernel is unavailable on {dt}: {why}") from exc
            full = selected = None
            reason = f"fused kernel unavailable: {why}"
            if (kind, dt, why) not in _warned:
                _warned.add((kind, dt, why))
                log.warning("fused %s kernel unavailable on %s (fused_kernel='auto'), using the plain PyTorch path: %s",
                            kind, dt, why)
    if full is None:
        scorer = spec.cls(inputs, "plain", reason, spec.plain)
    else:
        extra = {"compact": spec.compact and dt == "cpu"} if issubclass(spec.cls, _PhotometricScorer) else {}
        scorer = spec.cls(inputs, f"fused-{dt}", reason, full, selected, **extra)
    log.debug("%s scorer on %s: %s (%s)", kind, dt, scorer.implementation, reason)
    return scorer


__all__ = [
    "Scorer",
    "WarpGeometry",
    "Planes",
    "Support",
    "PhotometricInputs",
    "SourceDepths",
    "CorrelationScorer",
    "NCCScorer",
    "ReprojectionScorer",
    "KINDS",
    "gather_views",
    "make_scorer",
]
