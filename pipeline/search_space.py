"""The candidate set of one PatchMatch iteration: which planes are proposed, how many.

Owns the propagation offsets (fixed PatchMatch-RL neighbours, PROPAGATION_OFFSETS; adaptive
checkerboard sampling regions, CHECKERBOARD_REGIONS), the number of random perturbations
(NUM_PERTURBED*, per `refinement`), the reduced search of a 'local' last stage
(`last_stage_search`: LOCAL_*, `is_local_stage`; `at_last_scale`) and the counts `num_perturbed` /
`num_candidates`. Offsets are (dx, dy) in pixels of the stage's grid (x right, y down). Plain
constants and functions of PatchMatchOptions: no tensors.
"""
from __future__ import annotations

from .options import PatchMatchOptions

#: neighbour offsets (dx, dy) of candidate propagation (PatchMatch-RL: +-1, +-3, +-5 on row/column)
PROPAGATION_OFFSETS: tuple[tuple[int, int], ...] = tuple(
    [(s * k, 0) for k in (1, 3, 5) for s in (-1, 1)] + [(0, s * k) for k in (1, 3, 5) for s in (-1, 1)]
)
#: random candidates appended after propagation: (d', n), (d, n'), (d', n'), (random d, random n)
NUM_PERTURBED = 4
NUM_CANDIDATES = 1 + len(PROPAGATION_OFFSETS) + NUM_PERTURBED


def _rotate_offsets(offsets, quarter_turns: int) -> tuple[tuple[int, int], ...]:
    out = list(offsets)
    for _ in range(quarter_turns):
        out = [(-dy, dx) for dx, dy in out]
    return tuple(out)


#: adaptive checkerboard propagation (ACMH): 8 sampling regions of offsets (dx, dy), each of odd
#: |dx| + |dy| (the other checkerboard colour): 4 near V-shaped regions of 7 pixels opening up,
#: left, down, right, and 4 far strips of 11 pixels (distance 3, 5, ..., 23) in the same directions
CHECKERBOARD_REGIONS: tuple[tuple[tuple[int, int], ...], ...] = tuple(
    [_rotate_offsets([(0, -1)] + [(s * k, -(k + 1)) for k in (1, 2, 3) for s in (-1, 1)], r) for r in range(4)]
    + [_rotate_offsets([(0, -(2 * k + 1)) for k in range(1, 12)], r) for r in range(4)]
)
#: random refinement candidates of refinement='separate': the 'paired' four plus (random d, n)
#: and (d, random n)
NUM_PERTURBED_SEPARATE = 6


#: last_stage_search 'local': the propagated neighbours kept (indices into PROPAGATION_OFFSETS:
#: the +-1 row and column neighbours; into CHECKERBOARD_REGIONS: the 4 near V-shaped regions)
#: and the perturbations kept (d', n), (d, n'), (d', n') (no random planes)
LOCAL_PROPAGATION = (0, 1, 6, 7)
LOCAL_REGIONS = (0, 1, 2, 3)
NUM_PERTURBED_LOCAL = 3


def is_local_stage(options: PatchMatchOptions, stage: int) -> bool:
    """True when last_stage_search is 'local' and `stage` (not the first) runs at the last
    stage's resolution (the last stage, and any stage before it at that same scale)."""
    return options.last_stage_search == "local" and at_last_scale(options, stage)


def at_last_scale(options: PatchMatchOptions, stage: int) -> bool:
    """True when `stage` (not the first) runs at the last stage's resolution (the last stage, and
    any stage before it at that same scale): the stages of `last_stage_search` and
    `last_stage_window`. A stage index past `options.scales` (a hand-built StageProblem) is not."""
    return 0 < stage < len(options.scales) and options.scales[stage] == options.scales[-1]


def num_perturbed(options: PatchMatchOptions, stage: int | None = None) -> int:
    """Random candidates per pixel after the propagated ones at `stage` (None: a full stage)."""
    if stage is not None and is_local_stage(options, stage):
        return NUM_PERTURBED_LOCAL
    return NUM_PERTURBED if options.refinement == "paired" else NUM_PERTURBED_SEPARATE


def num_candidates(options: PatchMatchOptions, stage: int | None = None) -> int:
    """Candidates per pixel and iteration under `options` at `stage` (None: a stage that is not
    a 'local' last stage), current plane first, not counting the planar prior's plane (appended
    last at stages that have one)."""
    local = stage is not None and is_local_stage(options, stage)
    if options.propagation == "fixed":
        props = len(LOCAL_PROPAGATION) if local else len(PROPAGATION_OFFSETS)
    else:
        props = len(LOCAL_REGIONS) if local else len(CHECKERBOARD_REGIONS)
    return 1 + props + num_perturbed(options, stage)
