"""Shape checks at the entry of public tensor functions (in the style of kornia's
KORNIA_CHECK_SHAPE): one helper instead of a hand-written check per module.

Owns `check_shape` and the argument check of the supporting-pixel primitives; imports nothing from the rest of `pipeline` (so `scoring`, `kernels`
and `scorers` can all use it without importing each other).
"""
from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor


def check_shape(x: Tensor, dims: Sequence[str], name: str, sizes: dict[str, int] | None = None) -> dict[str, int]:
    """Check that tensor `x` has one axis per entry of `dims` and return the sizes bound so far.

    dims: per axis a number ("3": that size exactly), a name ("H": any size, but the same size
    wherever the name recurs, here and in `sizes`) or "*" (any size). sizes: names already bound
    by earlier checks of the same call (updated in place), so
    `check_shape(depth, ["N", "H", "W"], "depth", s)` after `check_shape(ref, ["C", "H", "W"], "ref", s)`
    checks that both share (H, W). Raises ValueError "<name> must be (<dims with the bound
    sizes>), got (<shape>)".
    """
    bound = {} if sizes is None else sizes
    shape = tuple(x.shape)
    ok = len(shape) == len(dims)
    new: dict[str, int] = {}
    if ok:
        for d, n in zip(dims, shape):
            if d == "*":
                continue
            if d.isdigit():
                ok = int(d) == n
            else:
                want = bound.get(d, new.get(d))
                ok = want is None or want == n
                new.setdefault(d, n)
            if not ok:
                break
    if not ok:
        want = ", ".join(d if d.isdigit() or d == "*" or d not in bound else f"{d}={bound[d]}" for d in dims)
        raise ValueError(f"{name} must be ({want}), got {shape}")
    bound.update(new)
    return bound


def check_support_args(ref, src, depth, normal, K_ref, K_src, src_T_ref, offsets, weights) -> dict[str, int]:
    """Shapes of the supporting-pixel primitives' arguments (`pipeline.scoring.support_correlation`
    and `support_ncc`, and their fused kernels): ref (C, H, W), src (S, C, Hs, Ws), depth
    (N, H, W), normal (N, 3, H, W), K_ref (3, 3), K_src (S, 3, 3), src_T_ref (S, 4, 4), offsets
    (Q, 2), weights (Q, H, W). Returns the bound sizes; weights None: not checked (compact
    supports are checked by their caller)."""
    d: dict[str, int] = {}
    check_shape(ref, ["C", "H", "W"], "ref", d)
    check_shape(src, ["S", "C", "Hs", "Ws"], "src", d)
    check_shape(depth, ["N", "H", "W"], "depth", d)
    check_shape(normal, ["N", "3", "H", "W"], "normal", d)
    check_shape(K_ref, ["3", "3"], "K_ref", d)
    check_shape(K_src, ["S", "3", "3"], "K_src", d)
    check_shape(src_T_ref, ["S", "4", "4"], "src_T_ref", d)
    check_shape(offsets, ["Q", "2"], "offsets", d)
    if weights is not None:
        check_shape(weights, ["Q", "H", "W"], "weights", d)
    return d


__all__ = ["check_shape", "check_support_args"]
