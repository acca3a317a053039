"""MVSNet / PatchmatchNet folders: `cams/<frame>_cam.txt` camera files (extrinsic, intrinsic,
optional depth line), `pair.txt` source lists, and `read_mvsnet`, which reads a folder into a
`RawScene` (views numbered by frame; a pair file may list only some views, or none of a
view's sources). Errors name file, line and field.

No view selection and no working-resolution scaling here (`views.py`, `reader.py`).
"""
from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import numpy as np

from service.scene_paths import _confine_image, _err, _mvsnet_images, _resolve_dir, _scene_folders
from service.scenes.checks import check_K, check_pose
from service.scenes.images import probe_image
from service.scenes.types import RawScene
from service.spec import MvsnetSource

log = logging.getLogger(__name__)

__all__ = ["MVSNET_DEFAULT_NUM_DEPTH", "read_mvsnet", "read_mvsnet_cam", "read_pair_file"]

MVSNET_DEFAULT_NUM_DEPTH = 192  # depth planes of a depth line 'min interval' without a count
_CAM_RE = re.compile(r"^(\d+)_cam\.txt$")


def read_mvsnet_cam(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[float, float] | None]:
    """(cam_T_world (4,4), K (3,3), depth range or None) of one MVSNet cam file."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise _err(f"cannot read camera file: {e}", path) from None
    lines = [ln.strip() for ln in text.splitlines()]

    def block(tag: str, rows: int, cols: int) -> np.ndarray:
        try:
            at = lines.index(tag)
        except ValueError:
            raise _err(f"no '{tag}' line", path, tag) from None
        vals: list[float] = []
        j = at + 1
        while len(vals) < rows * cols and j < len(lines):
            if lines[j]:
                for t in lines[j].split():
                    try:
                        vals.append(float(t))
                    except ValueError:
                        raise _err(f"line {j + 1}: '{t}' is not a number", path, tag) from None
            j += 1
        if len(vals) < rows * cols:
            raise _err(f"expected {rows}x{cols} numbers after '{tag}', got {len(vals)}", path, tag)
        m = np.array(vals[: rows * cols]).reshape(rows, cols)
        if not np.all(np.isfinite(m)):
            raise _err("values must be finite (found NaN or inf)", path, tag)
        return m, j

    E, _ = block("extrinsic", 4, 4)
    K, end = block("intrinsic", 3, 3)
    if np.abs(E[3] - np.array([0, 0, 0, 1.0])).max() > 1e-9:
        raise _err("last row of the 4x4 extrinsic must be 0 0 0 1", path, "extrinsic")
    check_pose(E, path, "extrinsic")
    # Negligible skew (decomposition noise, e.g. DTU's 0.0002 px) is dropped: PINHOLE cameras.
    if abs(K[0, 1]) < 1e-2:
        K[0, 1] = 0.0
    check_K(K, path, "intrinsic")
    depth = None
    rest = [ln for ln in lines[end:] if ln]
    if rest:
        try:
            d = [float(t) for t in rest[0].split()]
        except ValueError:
            raise _err(f"depth line '{rest[0]}' is not numeric", path, "depth") from None
        if len(d) >= 2 and all(math.isfinite(x) for x in d):
            dmin, dint = d[0], d[1]
            if len(d) >= 4:
                dmax = d[3]
            else:
                num = int(d[2]) if len(d) >= 3 else MVSNET_DEFAULT_NUM_DEPTH
                dmax = dmin + dint * (num - 1)
            if not (dmin > 0 and dmax > dmin):
                raise _err(f"depth range min must be > 0 and < max, got ({dmin:g}, {dmax:g})", path, "depth")
            depth = (dmin, dmax)
        elif d:
            raise _err(f"depth line needs 'depth_min depth_interval [num] [max]', got '{rest[0]}'", path, "depth")
    return E, K, depth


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
        raise _err("pair file does not exist", path, "scene.pair_file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise _err(f"cannot read pair file: {e}", path, "scene.pair_file") from None
    toks_lines = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
    if not toks_lines:
        raise _err("pair file is empty", path, "view count")
    view_of = {fid: v for v, fid in enumerate(ids)}
    N = len(ids)
    known = f"views {ids[0]}..{ids[-1]}" if ids == list(range(ids[0], ids[-1] + 1)) else f"{N} camera files"
    lineno, t = toks_lines[0]
    try:
        n = int(t[0])
    except (ValueError, IndexError):
        raise _err(f"line {lineno}: first line must be the number of views", path, "view count") from None
    if not (0 < n <= N):
        raise _err(f"pair file lists {n} views but the cams folder has {N}", path, "view count")
    out: list[list[tuple[int, float]] | None] = [None] * N
    src_line: dict[int, int] = {}
    k = 1
    for _ in range(n):
        if k >= len(toks_lines):
            raise _err(f"pair file ends early: expected {n} views", path, "view id")
        ln_ref, tref = toks_lines[k]
        try:
            ref = int(tref[0])
        except (ValueError, IndexError):
            raise _err(f"line {ln_ref}: '{' '.join(tref)}' is not a view id", path, "view id") from None
        if ref not in view_of:
            raise _err(f"line {ln_ref}: view {ref} has no camera file ({known})", path, "view id")
        rv = view_of[ref]
        if out[rv] is not None:
            raise _err(f"line {ln_ref}: view {ref} is listed twice", path, "view id")
        if k + 1 >= len(toks_lines):
            raise _err(f"line {ln_ref}: view {ref} has no source line", path, "sources")
        ln_src, ts = toks_lines[k + 1]
        k += 2
        try:
            m = int(ts[0])
            vals = [float(x) for x in ts[1:]]
        except (ValueError, IndexError):
            raise _err(f"line {ln_src}: source line must be 'count id score ...'", path, "sources") from None
        if m < 0 or len(vals) != 2 * m:
            raise _err(f"line {ln_src}: says {m} sources but has {len(vals) // 2}", path, "sources")
        srcs = []
        for a in range(m):
            sid, score = vals[2 * a], vals[2 * a + 1]
            if sid != int(sid) or int(sid) not in view_of:
                raise _err(
                    f"line {ln_src}: source view {sid:g} of view {ref} has no camera file ({known})",
                    path,
                    "sources",
                )
            if int(sid) == ref:
                raise _err(f"line {ln_src}: view {ref} lists itself as a source", path, "sources")
            if not math.isfinite(score):
                raise _err(f"line {ln_src}: score must be finite", path, "sources")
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
            raise _err(f"two camera files for view {fid}: {found[fid].name} and {f.name}", cams_dir,
                       "scene.cams_dir")
        found[fid] = f
    return found


def _mvsnet_image_of(fid: int, by_stem: dict[str, Path]) -> Path | None:
    img = by_stem.get(f"{fid:08d}")
    if img is None:  # other zero paddings ('12.jpg', '000012.png')
        img = next((f for st, f in by_stem.items() if st.isdigit() and int(st) == fid), None)
    return img


def read_mvsnet(src: MvsnetSource, root: Path) -> RawScene:
    """The MVSNet folder of `src` (scene folder `root`) as a RawScene: one view per camera
    file in frame order, image headers probed (one size for all), depth ranges from the cam
    files when every file has a depth line, source lists from pair.txt."""
    cams_dir = _resolve_dir(root, src.cams_dir)
    if not cams_dir.is_dir():
        raise _err("camera folder does not exist", cams_dir, "scene.cams_dir")
    images_dir = _resolve_dir(root, src.images_dir).resolve()
    if not images_dir.is_dir():
        raise _err("image folder does not exist", images_dir, "scene.images_dir")
    cam_files = _mvsnet_cam_files(cams_dir)
    if not cam_files:
        raise _err("no camera files (expected %08d_cam.txt)", cams_dir, "scene.cams_dir")
    ids = sorted(cam_files)  # frame ids; view index i is frame ids[i]
    N = len(ids)
    if N == 1:
        raise _err(
            f"the cams folder has one view only ({cam_files[ids[0]].name}); multi-view stereo needs "
            "at least two views that overlap",
            cams_dir,
            "scene.cams_dir",
        )
    by_stem = _mvsnet_images(images_dir)
    folders = _scene_folders(root, images_dir)
    K = np.zeros((N, 3, 3))
    cam_T_world = np.zeros((N, 4, 4))
    sizes = np.zeros((N, 2), dtype=np.int64)
    ranges = np.zeros((N, 2))
    have_range = True
    paths = []
    for i, fid in enumerate(ids):
        E, Ki, dr = read_mvsnet_cam(cam_files[fid])
        cam_T_world[i] = E
        K[i] = Ki
        if dr is None:
            have_range = False
        else:
            ranges[i] = dr
        img = _mvsnet_image_of(fid, by_stem)
        if img is None:
            raise _err(f"image of view {fid} not found (expected {fid:08d}.<png|jpg|...>)", images_dir, "image")
        img = _confine_image(img.name, img, folders, img, "image")
        hw = probe_image(img)
        if i > 0 and tuple(sizes[0]) != hw:
            raise _err(
                f"image is {hw[1]}x{hw[0]} but view {ids[0]} is {sizes[0][1]}x{sizes[0][0]}; all images "
                "of an MVSNet folder must have one size",
                img,
                "image size",
            )
        sizes[i] = hw
        paths.append(img)
    pair_path = _resolve_dir(root, src.pair_file)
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
        depth_ranges=ranges if have_range else None,
        pairs=pairs,
        pair_file=pair_path,
        pair_lines=pair_lines,
    )

