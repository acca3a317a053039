"""MVSNet / PatchmatchNet folders: `cams/<frame>_cam.txt` camera files (extrinsic, intrinsic,
optional depth line), `pair.txt` source lists, and `read_mvsnet`, which reads a folder into a
`RawScene` (views numbered by frame; a pair file may list only some views, or none of a
view's sources). A depth line of two or three values is read as `scene.depth_line` says:
MVSNet's 'depth_min depth_interval [num_depth]' or 'depth_min depth_max [num_depth]'; under
'auto' the MVSNet reading is refused when implausible (`check_interval_reading`). Errors name
file, line and field.

No view selection and no working-resolution scaling here (`views.py`, `reader.py`).
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from patchflow.service.scenes.paths import confine_image, mvsnet_images, resolve_dir, scene_error, scene_folders
from patchflow.service.scenes.checks import check_K, check_pose
from patchflow.service.scenes.images import probe_image
from patchflow.service.scenes.types import RawScene
from patchflow.service.job.spec import MvsnetSource

log = logging.getLogger(__name__)

__all__ = [
    "MVSNET_DEFAULT_NUM_DEPTH",
    "DepthLine",
    "check_interval_reading",
    "depth_line_range",
    "implied_interval_max",
    "mvsnet_depth_ranges",
    "parallax_limits",
    "read_cam_file",
    "read_mvsnet",
    "read_mvsnet_cam",
    "read_pair_file",
]

MVSNET_DEFAULT_NUM_DEPTH = 192  # depth planes of a depth line 'min interval' without a count
PARALLAX_LIMIT_PX = 1.0  # parallax below which depths are indistinguishable (parallax_limits)
_CAM_RE = re.compile(r"^(\d+)_cam\.txt$")


@dataclass(frozen=True)
class DepthLine:
    """The depth line of one cam file: its numbers, 1-based line number and text."""

    values: tuple[float, ...]
    lineno: int
    text: str


def read_mvsnet_cam(
    path: Path, depth_line: str = "interval"
) -> tuple[np.ndarray, np.ndarray, tuple[float, float] | None]:
    """(cam_T_world (4,4), K (3,3), depth range (min, max) scene units or None) of one MVSNet
    cam file; `depth_line` ('interval', 'max' or 'auto', as `MvsnetSource.depth_line`) reads
    a depth line of two or three values ('auto' without the camera-geometry check)."""
    E, K, line = read_cam_file(path)
    if line is None:
        return E, K, None
    reading = depth_line
    if depth_line == "auto":
        check_interval_reading([line], [path])
        reading = "interval"
    return E, K, depth_line_range(line, reading, path)


def read_cam_file(path: Path) -> tuple[np.ndarray, np.ndarray, DepthLine | None]:
    """(cam_T_world (4,4), K (3,3), its depth line or None) of one MVSNet cam file."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise scene_error(f"cannot read camera file: {e}", path) from None
    lines = [ln.strip() for ln in text.splitlines()]

    def block(tag: str, rows: int, cols: int) -> np.ndarray:
        try:
            at = lines.index(tag)
        except ValueError:
            raise scene_error(f"no '{tag}' line", path, tag) from None
        vals: list[float] = []
        j = at + 1
        while len(vals) < rows * cols and j < len(lines):
            if lines[j]:
                for t in lines[j].split():
                    try:
                        vals.append(float(t))
                    except ValueError:
                        raise scene_error(f"line {j + 1}: '{t}' is not a number", path, tag) from None
            j += 1
        if len(vals) < rows * cols:
            raise scene_error(f"expected {rows}x{cols} numbers after '{tag}', got {len(vals)}", path, tag)
        m = np.array(vals[: rows * cols]).reshape(rows, cols)
        if not np.all(np.isfinite(m)):
            raise scene_error("values must be finite (found NaN or inf)", path, tag)
        return m, j

    E, _ = block("extrinsic", 4, 4)
    K, end = block("intrinsic", 3, 3)
    if np.abs(E[3] - np.array([0, 0, 0, 1.0])).max() > 1e-9:
        raise scene_error("last row of the 4x4 extrinsic must be 0 0 0 1", path, "extrinsic")
    check_pose(E, path, "extrinsic")
    # Negligible skew (decomposition noise, e.g. DTU's 0.0002 px) is dropped: PINHOLE cameras.
    if abs(K[0, 1]) < 1e-2:
        K[0, 1] = 0.0
    check_K(K, path, "intrinsic")
    at = next((j for j in range(end, len(lines)) if lines[j]), None)
    if at is None:
        return E, K, None
    try:
        d = tuple(float(t) for t in lines[at].split())
    except ValueError:
        raise scene_error(f"line {at + 1}: depth line '{lines[at]}' is not numeric", path, "depth") from None
    if len(d) < 2 or not all(math.isfinite(x) for x in d):
        raise scene_error(
            f"line {at + 1}: depth line needs 'depth_min depth_interval [num_depth] [depth_max]' "
            f"(or 'depth_min depth_max' with scene.depth_line: max), got '{lines[at]}'",
            path,
            "depth",
        )
    return E, K, DepthLine(d, at + 1, lines[at])


def depth_line_range(line: DepthLine, reading: str, path: Path) -> tuple[float, float]:
    """(min, max) scene units of a depth line read as `reading`: 'interval' ('depth_min
    depth_interval [num_depth]', max = min + interval x (num_depth - 1)) or 'max' ('depth_min
    depth_max [num_depth]'); four values ('min interval num max') give (min, max) either way."""
    d = line.values
    if len(d) >= 4:
        lo, hi, how = d[0], d[3], "'depth_min depth_interval num_depth depth_max'"
    elif reading == "max":
        lo, hi, how = d[0], d[1], "'depth_min depth_max' (scene.depth_line: max)"
    else:
        lo, hi = d[0], implied_interval_max(d)
        how = "'depth_min depth_interval [num_depth]' (MVSNet's convention)"
    if not (lo > 0 and hi > lo):
        raise scene_error(
            f"line {line.lineno} '{line.text}' read as {how}: depth range min must be > 0 and < max, "
            f"got ({lo:g}, {hi:g})",
            path,
            "depth",
        )
    return lo, hi


def implied_interval_max(d: tuple[float, ...]) -> float:
    """Depth max of a line 'depth_min depth_interval [num_depth]': min + interval x (num - 1)."""
    num = int(d[2]) if len(d) >= 3 else MVSNET_DEFAULT_NUM_DEPTH
    return d[0] + d[1] * (num - 1)


def parallax_limits(cam_T_world: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) depth, scene units, reference camera, beyond which a point moves less than
    `PARALLAX_LIMIT_PX` between view v and every other camera: f_v x b_v / 1 px with b_v an
    upper bound of v's longest baseline (its distance to the centroid of the camera centres
    plus the largest such distance), so the limit errs on the far side. inf where the
    cameras share one centre.

    cam_T_world: (N, 4, 4); K: (N, 3, 3) file pixels.
    """
    R, t = cam_T_world[:, :3, :3], cam_T_world[:, :3, 3]
    centres = -np.einsum("nji,nj->ni", R, t)  # N x 3, world
    r = np.linalg.norm(centres - centres.mean(axis=0), axis=1)
    baseline = r + r.max()
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    limit = f * baseline / PARALLAX_LIMIT_PX
    return np.where(baseline > 0, limit, np.inf)


def check_interval_reading(lines: list[DepthLine], paths: list[Path], limits: np.ndarray | None = None) -> None:
    """Raise PatchflowInputError naming the first cam file whose depth line of two or three
    values is implausible read as 'depth_min depth_interval [num_depth]': an interval larger
    than the minimum (max/min above num_depth, as a 'depth_min depth_max' line reads), or an
    implied maximum beyond `limits` (N,) (`parallax_limits`; None skips that check)."""
    short = np.array([len(ln.values) < 4 for ln in lines])
    d0 = np.array([ln.values[0] for ln in lines])
    d1 = np.array([ln.values[1] for ln in lines])
    hi = np.array([implied_interval_max(ln.values) for ln in lines])
    too_wide = short & (d1 > d0)
    beyond = short & (hi > limits) if limits is not None else np.zeros_like(short)
    bad = np.flatnonzero(too_wide | beyond)
    if bad.size == 0:
        return
    i = int(bad[0])
    reasons = []
    if too_wide[i]:
        reasons.append(f"the interval {d1[i]:g} is larger than the minimum {d0[i]:g}")
    if beyond[i]:
        reasons.append(f"beyond {limits[i]:.4g} no camera pair sees 1 px of parallax")
    raise scene_error(_ambiguity_message(lines[i], hi[i], reasons, bad.size, len(lines)), paths[i], "depth")


def _ambiguity_message(line: DepthLine, hi: float, reasons: list[str], n_bad: int, n: int) -> str:
    d = line.values
    num = int(d[2]) if len(d) >= 3 else MVSNET_DEFAULT_NUM_DEPTH
    msg = (
        f"line {line.lineno} '{line.text}' is ambiguous: read as 'depth_min depth_interval' (MVSNet's "
        f"convention, {num} planes) it gives depth {d[0]:g}..{hi:.6g}, implausible ({'; '.join(reasons)})"
    )
    if d[1] > d[0]:
        step = (d[1] - d[0]) / (num - 1)
        msg += (
            f"; read as 'depth_min depth_max' (PatchmatchNet's tools) it gives {d[0]:g}..{d[1]:g}. "
            f"{n_bad} of {n} cam files have such a line. Set scene.depth_line: max in the job spec for "
            f"'depth_min depth_max' lines (interval keeps MVSNet's reading), or write the line "
            f"unambiguously as 'depth_min depth_interval num_depth depth_max', e.g. "
            f"'{d[0]:g} {step:.6g} {num} {d[1]:g}'"
        )
    else:
        msg += (
            f". {n_bad} of {n} cam files have such a line. Check it; write it as 'depth_min "
            f"depth_interval num_depth depth_max', or set scene.depth_line: interval to use it as it is"
        )
    return msg


def mvsnet_depth_ranges(
    lines: list[DepthLine | None], paths: list[Path], cam_T_world: np.ndarray, K: np.ndarray, depth_line: str
) -> tuple[np.ndarray | None, str | None]:
    """((N, 2) depth ranges, scene units, or None when a cam file has no depth line; how the
    lines were read) of a folder's cam files under `depth_line` ('auto', 'interval', 'max').

    'auto' reads two or three values as 'depth_min depth_interval [num_depth]' after
    `check_interval_reading` with the cameras' `parallax_limits`; cam_T_world: (N, 4, 4);
    K: (N, 3, 3) file pixels.
    """
    if any(ln is None for ln in lines):
        return None, None
    reading = depth_line
    if depth_line == "auto":
        check_interval_reading(lines, paths, parallax_limits(cam_T_world, K))
        reading = "interval"
    ranges = np.array([depth_line_range(ln, reading, p) for ln, p in zip(lines, paths)])
    if all(len(ln.values) >= 4 for ln in lines):
        how = "'depth_min depth_interval num_depth depth_max'"
    elif reading == "max":
        how = "'depth_min depth_max' (scene.depth_line: max)"
    else:
        how = f"'depth_min depth_interval' (MVSNet's convention, scene.depth_line: {depth_line})"
    return ranges, f"the cam files' depth lines, read as {how}"


def read_pair_file(path: Path, num_views: int) -> list[list[tuple[int, float]]]:
    """Per view, (source id, score) pairs of an MVSNet pair.txt over views 0..num_views-1."""
    return _read_pair_file(path, list(range(num_views)))[0]


def _read_pair_file(path: Path, ids: list[int]) -> tuple[list[list[tuple[int, float]]], dict[int, int]]:
    """(per view index, (source view index, score) pairs; view index -> line number of its
    source line) of an MVSNet pair.txt whose view ids are the frame ids `ids` (sorted; view
    index i is frame ids[i]).

    Writers of PatchmatchNet/MVSNet folders number views by frame (ids need not be 0..N-1),
    may list only some of the views (the others get no sources and are not reconstructed, but
    may still be sources) and may give a view zero sources.
    """
    if not path.is_file():
        raise scene_error("pair file does not exist", path, "scene.pair_file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise scene_error(f"cannot read pair file: {e}", path, "scene.pair_file") from None
    toks_lines = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    if not toks_lines:
        raise scene_error("pair file is empty", path, "view count")
    view_of = {fid: v for v, fid in enumerate(ids)}
    N = len(ids)
    known = f"views {ids[0]}..{ids[-1]}" if ids == list(range(ids[0], ids[-1] + 1)) else f"{N} camera files"
    lineno, t = toks_lines[0]
    try:
        n = int(t[0])
    except (ValueError, IndexError):
        raise scene_error(f"line {lineno}: first line must be the number of views", path, "view count") from None
    if not (0 < n <= N):
        raise scene_error(f"pair file lists {n} views but the cams folder has {N}", path, "view count")
    out: list[list[tuple[int, float]] | None] = [None] * N
    src_line: dict[int, int] = {}
    k = 1
    for _ in range(n):
        if k >= len(toks_lines):
            raise scene_error(f"pair file ends early: expected {n} views", path, "view id")
        ln_ref, tref = toks_lines[k]
        try:
            ref = int(tref[0])
        except (ValueError, IndexError):
            raise scene_error(f"line {ln_ref}: '{' '.join(tref)}' is not a view id", path, "view id") from None
        if ref not in view_of:
            raise scene_error(f"line {ln_ref}: view {ref} has no camera file ({known})", path, "view id")
        rv = view_of[ref]
        if out[rv] is not None:
            raise scene_error(f"line {ln_ref}: view {ref} is listed twice", path, "view id")
        if k + 1 >= len(toks_lines):
            raise scene_error(f"line {ln_ref}: view {ref} has no source line", path, "sources")
        ln_src, ts = toks_lines[k + 1]
        k += 2
        try:
            m = int(ts[0])
            vals = [float(x) for x in ts[1:]]
        except (ValueError, IndexError):
            raise scene_error(f"line {ln_src}: source line must be 'count id score ...'", path, "sources") from None
        if m < 0 or len(vals) != 2 * m:
            raise scene_error(f"line {ln_src}: says {m} sources but has {len(vals) // 2}", path, "sources")
        srcs = []
        for a in range(m):
            sid, score = vals[2 * a], vals[2 * a + 1]
            if sid != int(sid) or int(sid) not in view_of:
                raise scene_error(
                    f"line {ln_src}: source view {sid:g} of view {ref} has no camera file ({known})",
                    path,
                    "sources",
                )
            if int(sid) == ref:
                raise scene_error(f"line {ln_src}: view {ref} lists itself as a source", path, "sources")
            if not math.isfinite(score):
                raise scene_error(f"line {ln_src}: score must be finite", path, "sources")
            srcs.append((view_of[int(sid)], score))
        out[rv] = srcs
        src_line[rv] = ln_src
    return [o if o is not None else [] for o in out], src_line


def _mvsnet_cam_files(cams_dir: Path) -> dict[int, Path]:
    """Frame id -> camera file (<digits>_cam.txt) of an MVSNet cams folder."""
    found: dict[int, Path] = {}
    for f in sorted(cams_dir.iterdir()):
        m = _CAM_RE.match(f.name)
        if not m:
            continue
        fid = int(m.group(1))
        if fid in found:
            raise scene_error(f"two camera files for view {fid}: {found[fid].name} and {f.name}", cams_dir,
                       "scene.cams_dir")
        found[fid] = f
    return found


def _mvsnet_image_of(fid: int, by_stem: dict[str, Path]) -> Path | None:
    img = by_stem.get(f"{fid:08d}")
    if img is None:  # other zero paddings ('12.jpg', '000012.png')
        img = next((f for st, f in by_stem.items() if st.isdigit() and int(st) == fid), None)
    return img


def read_mvsnet(src: MvsnetSource, root: Path, use_depth_lines: bool = True) -> RawScene:
    """The MVSNet folder of `src` (scene folder `root`) as a RawScene: one view per camera
    file in frame order, image headers probed (one size for all), depth ranges from the cam
    files when every file has a depth line (read as `src.depth_line` says; not read when
    `use_depth_lines` is False, e.g. the job spec sets depth_range), source lists from pair.txt."""
    cams_dir = resolve_dir(root, src.cams_dir)
    if not cams_dir.is_dir():
        raise scene_error("camera folder does not exist", cams_dir, "scene.cams_dir")
    images_dir = resolve_dir(root, src.images_dir).resolve()
    if not images_dir.is_dir():
        raise scene_error("image folder does not exist", images_dir, "scene.images_dir")
    cam_files = _mvsnet_cam_files(cams_dir)
    if not cam_files:
        raise scene_error("no camera files (expected %08d_cam.txt)", cams_dir, "scene.cams_dir")
    ids = sorted(cam_files)  # frame ids; view index i is frame ids[i]
    N = len(ids)
    if N == 1:
        raise scene_error(
            f"the cams folder has one view only ({cam_files[ids[0]].name}); multi-view stereo needs "
            "at least two views that overlap",
            cams_dir,
            "scene.cams_dir",
        )
    by_stem = mvsnet_images(images_dir)
    folders = scene_folders(root, images_dir)
    K = np.zeros((N, 3, 3))
    cam_T_world = np.zeros((N, 4, 4))
    sizes = np.zeros((N, 2), dtype=np.int64)
    depth_lines: list[DepthLine | None] = []
    paths = []
    for i, fid in enumerate(ids):
        cam_T_world[i], K[i], line = read_cam_file(cam_files[fid])
        depth_lines.append(line)
        img = _mvsnet_image_of(fid, by_stem)
        if img is None:
            raise scene_error(f"image of view {fid} not found (expected {fid:08d}.<png|jpg|...>)", images_dir, "image")
        img = confine_image(img.name, img, folders, img, "image")
        hw = probe_image(img)
        if i > 0 and tuple(sizes[0]) != hw:
            raise scene_error(
                f"image is {hw[1]}x{hw[0]} but view {ids[0]} is {sizes[0][1]}x{sizes[0][0]}; all images "
                "of an MVSNet folder must have one size",
                img,
                "image size",
            )
        sizes[i] = hw
        paths.append(img)
    ranges, depth_origin = None, None
    if use_depth_lines:
        ranges, depth_origin = mvsnet_depth_ranges(depth_lines, [cam_files[f] for f in ids], cam_T_world, K,
                                                   src.depth_line)
    pair_path = resolve_dir(root, src.pair_file)
    pairs, pair_lines = _read_pair_file(pair_path, ids)
    unlisted = [paths[v].name for v in range(N) if v not in pair_lines]
    if unlisted:
        log.info("%d view(s) not listed in %s are used as sources only: %s", len(unlisted), pair_path,
                 unlisted[:5])
    return RawScene(
        names=[p.name for p in paths],
        image_paths=paths,
        K=K,
        cam_T_world=cam_T_world,
        original_sizes=sizes,
        distortion=[None] * N,
        points3d=None,
        obs_view=np.zeros(0, dtype=np.int64),
        obs_point=np.zeros(0, dtype=np.int64),
        depth_ranges=ranges,
        depth_origin=depth_origin,
        pairs=pairs,
        pair_file=pair_path,
        pair_lines=pair_lines,
    )

