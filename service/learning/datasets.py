"""Training-set readers: MVSNet-layout scenes with ground-truth depth (BlendedMVS and alike).

Owns the file I/O of training (`pipeline/train.py` stays pure): it reads cameras, pair files,
images and PFM depth maps, resizes them to the training resolution, and hands
`pipeline.train.TrainSample`s to the trainer. Bad files raise PatchflowInputError naming the
file and field.

Accepted layout (per scan folder; a root may hold many scan folders, e.g. BlendedMVS):
    cams/%08d_cam.txt            extrinsic (world-to-camera), intrinsic, depth_min interval [n] [max]
    pair.txt                     view count, then per view its id and "n id score id score ..."
    blended_images/%08d.jpg      (BlendedMVS; "_masked" variants are ignored) or images/%08d.{jpg,png}
    rendered_depth_maps/%08d.pfm (BlendedMVS) or depths/%08d.pfm: camera z, 0 = invalid
BlendedMVS has no normals: they are derived from the depth (`pipeline.losses.normals_from_depth`).
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from patchflow.pipeline.camera import scale_intrinsics
from patchflow.pipeline.fusion import consistency_mask
from patchflow.pipeline.losses import normals_from_depth
from patchflow.pipeline.options import FusionOptions
from patchflow.pipeline.pretrain import PretrainSample, from_train_sample, random_crop
from patchflow.pipeline.train import SyntheticTrainingData, TrainOptions, TrainSample, choose_sources, sample_from_arrays
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.fusion_step import map_getter
from patchflow.service.scenes import read_colmap, read_mvsnet_cam, read_pair_file, read_scene
from patchflow.service.job.spec import ColmapSource, JobSpec, OutputSpec
from patchflow.storage.export import read_pfm
from patchflow.storage.store import JobStore

IMAGE_DIRS = ("blended_images", "images")
DEPTH_DIRS = ("rendered_depth_maps", "depths")
IMAGE_EXTS = (".jpg", ".png", ".jpeg")


def read_depth_pfm(path: Path) -> np.ndarray:
    """(H, W) float32 depth of a PFM file; non-finite or negative values become 0 (invalid)."""
    try:
        d = read_pfm(path)
    except (OSError, ValueError) as e:
        raise PatchflowInputError(f"cannot read depth map: {e}", path=str(path), field="depth") from None
    if d.ndim != 2:
        raise PatchflowInputError(f"depth map must have one channel, got shape {d.shape}", path=str(path), field="depth")
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    return d


def _find_dir(scan: Path, names: tuple[str, ...], what: str) -> Path:
    for n in names:
        if (scan / n).is_dir():
            return scan / n
    raise PatchflowInputError(f"no {what} folder (looked for {', '.join(names)})", path=str(scan), field=what)


@dataclass
class MvsnetScan:
    """One scan folder: file paths per view, cameras at file resolution, pairs, depth ranges."""

    root: Path
    image_paths: list[Path]
    depth_paths: list[Path]
    K: np.ndarray  # (N, 3, 3) file resolution, (0, 0) pixel-centre convention
    cam_T_world: np.ndarray  # (N, 4, 4)
    depth_ranges: list[tuple[float, float] | None]
    pairs: list[list[int]]

    @property
    def num_views(self) -> int:
        return len(self.image_paths)


def read_scan(scan: str | Path) -> MvsnetScan:
    """Index one MVSNet-layout scan folder (see the module docstring); reads cameras and pairs,
    checks that every view has an image and a depth map."""
    scan = Path(scan)
    cams = scan / "cams"
    if not cams.is_dir():
        raise PatchflowInputError("no cams folder", path=str(scan), field="cams")
    cam_files = sorted(p for p in cams.glob("*_cam.txt"))
    if not cam_files:
        raise PatchflowInputError("cams folder has no *_cam.txt files", path=str(cams), field="cams")
    ids = []
    for p in cam_files:
        stem = p.name[: -len("_cam.txt")]
        if not stem.isdigit():
            raise PatchflowInputError("camera file name must be %08d_cam.txt", path=str(p), field="cams")
        ids.append(int(stem))
    if ids != list(range(len(ids))):
        raise PatchflowInputError(f"camera ids must be 0..{len(ids) - 1} without gaps", path=str(cams), field="cams")
    img_dir = _find_dir(scan, IMAGE_DIRS, "images")
    dep_dir = _find_dir(scan, DEPTH_DIRS, "depths")
    Ks, Ts, ranges, imgs, deps = [], [], [], [], []
    for i, p in enumerate(cam_files):
        E, K, dr = read_mvsnet_cam(p)
        Ks.append(K)
        Ts.append(E)
        ranges.append(dr)
        img = next((img_dir / f"{i:08d}{e}" for e in IMAGE_EXTS if (img_dir / f"{i:08d}{e}").is_file()), None)
        if img is None:
            raise PatchflowInputError(f"no image for view {i} ({i:08d}.jpg/.png)", path=str(img_dir), field="images")
        dep = dep_dir / f"{i:08d}.pfm"
        if not dep.is_file():
            raise PatchflowInputError(f"no depth map for view {i}", path=str(dep), field="depths")
        imgs.append(img)
        deps.append(dep)
    pairs = [[j for j, _ in row] for row in read_pair_file(scan / "pair.txt", len(cam_files))]
    return MvsnetScan(scan, imgs, deps, np.stack(Ks), np.stack(Ts), ranges, pairs)


def find_scans(root: str | Path) -> list[Path]:
    """Scan folders under `root`: root itself when it has cams/, else its sub-folders with cams/
    (BlendedMVS: root/<scan id>/{cams, blended_images, rendered_depth_maps})."""
    root = Path(root)
    if not root.is_dir():
        raise PatchflowInputError("training data folder does not exist", path=str(root), field="data")
    if (root / "cams").is_dir():
        return [root]
    scans = sorted(p for p in root.iterdir() if (p / "cams").is_dir())
    if not scans:
        raise PatchflowInputError("no scan folders with a cams/ folder found", path=str(root), field="data")
    return scans


def _read_image(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise PatchflowInputError("cannot decode image", path=str(path), field="images")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class MvsnetTrainingSet:
    """Training samples from MVSNet-layout scans with depth maps, resized to the training size.

    `sample(step)` is a pure function of (options.seed, step) like
    `pipeline.train.SyntheticTrainingData.sample`: it picks a scan and a reference view, then
    `options.num_best` sources of the `best_pool` best pairs plus random others (paper).
    Images are area-resized, depth maps resized by nearest neighbour, K scaled accordingly.
    """

    def __init__(self, root: str | Path, options: TrainOptions, scans: list[str] | None = None):
        self.options = options
        paths = find_scans(root)
        if scans is not None:
            wanted = set(scans)
            paths = [p for p in paths if p.name in wanted]
            if not paths:
                raise PatchflowInputError(f"none of the scans {sorted(wanted)} found", path=str(root), field="scans")
        self.scans = [read_scan(p) for p in paths]
        for sc in self.scans:
            if sc.num_views < 2:
                raise PatchflowInputError("a scan needs at least 2 views", path=str(sc.root), field="cams")

    def __len__(self) -> int:
        return len(self.scans)

    def _view(self, sc: MvsnetScan, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(image (h, w, 3) uint8, K (3, 3)) of view i at the training size."""
        img = _read_image(sc.image_paths[i])
        H, W = img.shape[:2]
        h, w = self.options.height, self.options.width
        if (H, W) != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if h < H else cv2.INTER_LINEAR)
        return img, scale_intrinsics(sc.K[i], w / W, h / H)

    def sample(self, step: int) -> TrainSample:
        o = self.options
        rng = np.random.default_rng([o.seed, int(step), 29])
        sc = self.scans[int(rng.integers(len(self.scans)))]
        ref = int(rng.integers(sc.num_views))
        src = choose_sources(sc.pairs[ref], sc.num_views, ref, rng, o.num_sources, o.best_pool, o.num_best)
        views = [ref] + src
        images, Ks = zip(*(self._view(sc, i) for i in views))
        depth = read_depth_pfm(sc.depth_paths[ref])
        h, w = o.height, o.width
        if depth.shape != (h, w):
            img0 = cv2.imread(str(sc.image_paths[ref]), cv2.IMREAD_UNCHANGED)
            if img0 is not None and img0.shape[:2] != depth.shape:
                raise PatchflowInputError(
                    f"depth map is {depth.shape[1]}x{depth.shape[0]} but its image is "
                    f"{img0.shape[1]}x{img0.shape[0]}", path=str(sc.depth_paths[ref]), field="depths",
                )
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        T = sc.cam_T_world[views]
        return sample_from_arrays(
            np.stack(images), np.stack(Ks), T, depth, None, list(range(len(views))), sc.depth_ranges[ref]
        )


# ---------------------------------------------------------------------------------------------
# Posed RGB-D sequences (hololens layout) and pseudo-labelled scenes, for the supervised
# pre-training stage (`pipeline/pretrain.py`) and the REINFORCE stage.

EVAL_FRAMES: tuple[int, ...] = (19, 34, 49, 68, 84, 109, 132, 159, 174)
"""Reference frames of benchmarks/depth_quality.py on hololens_000_dev (image numbers)."""

EVAL_RADIUS = 4
"""Neighbours on each side of an evaluation frame that are excluded from training too (its
sources in the benchmark are -3..+1)."""


def frame_exclusion(frames=EVAL_FRAMES, radius: int = EVAL_RADIUS) -> set[int]:
    """Frame numbers f - radius .. f + radius of every frame f (the training exclusion list)."""
    return {int(f) + d for f in frames for d in range(-radius, radius + 1)}


def _frame_number(name: str) -> int | None:
    stem = Path(name).stem
    return int(stem) if stem.isdigit() else None


def _is_excluded(name: str, exclude_names: set[str], exclude_numbers: set[int]) -> bool:
    num = _frame_number(name)
    return name in exclude_names or Path(name).name in exclude_names or (num is not None and num in exclude_numbers)


def smooth_normals(depth, K, radius: int = 2, max_rel_spread: float = 0.05):
    """Camera-frame normals (3, H, W) of a noisy sensor depth map (H, W) (torch, 0 = invalid).

    The depth is box-filtered over (2 radius + 1)^2 valid pixels first, but only where the
    window's depths spread by less than max_rel_spread (no smoothing across discontinuities,
    whose pixels get no normal); then `pipeline.losses.normals_from_depth`.
    """
    k = 2 * radius + 1
    valid = (depth > 0).to(depth.dtype)
    pad = (radius, radius, radius, radius)
    s = F.avg_pool2d(F.pad((depth * valid)[None, None], pad), k, stride=1)[0, 0]
    c = F.avg_pool2d(F.pad(valid[None, None], pad), k, stride=1)[0, 0]
    big = torch.where(valid > 0, depth, torch.zeros_like(depth))
    small = torch.where(valid > 0, depth, torch.full_like(depth, float("inf")))
    dmax = F.max_pool2d(F.pad(big[None, None], pad), k, stride=1)[0, 0]
    dmin = -F.max_pool2d(F.pad(-small[None, None], pad, value=-float("inf")), k, stride=1)[0, 0]
    ok = (valid > 0) & (c > 0.5) & ((dmax - dmin) < max_rel_spread * depth)
    sm = torch.where(ok, s / c.clamp_min(1e-6), torch.zeros_like(depth))
    return normals_from_depth(sm, K)


class RgbdSequenceSet:
    """(reference, sources) samples of a posed RGB-D sequence: images/, depth_gt/ (uint16 mm,
    0 = invalid, same grid and K as the image) and a COLMAP sparse model with the poses.

    View selection is the one inference uses (`service.scenes.read_scene`: sources ranked by
    shared sparse points with a triangulation-angle check), computed with a pool of
    `source_pool` sources; sources in the exclusion list are dropped from a view's ranking and
    the best `num_sources` remaining ones are its sources. A view is a training reference when
    it is not excluded, has at least `min_sources` allowed sources and a depth scale (below).

    Depth targets are in the units of the poses. The sensor depth of a frame disagrees with
    the sparse SfM points (which are triangulated with the given poses, so they fix the scale
    the engine reconstructs in) by a frame-dependent factor of a few percent (docs/results.md),
    so with `rescale_to_sfm` each frame's sensor depth is multiplied by the median of
    z_sparse / z_sensor over the sparse points it observes (at least `min_scale_points` with a
    valid sensor depth, else the frame is no reference and its depth is not used for
    visibility labels). `scale[v]` holds the factors.

    exclude: image names and/or frame numbers (ints, matched to numeric file stems) that must
    never be a reference or a source of any sample.

    label_sigma_rel: the samples' `depth_sigma_floor` (0: the per-scale sigmas as they are).
    Sensor depth is less precise than the image geometry the scorer is asked to resolve (on
    hololens_000_dev the rescaled sensor depth and the sparse points differ by 2.2 %, median
    |z_sparse - z_sensor| / z_sensor), so a floor of about 3 % looks natural; but a run with
    0.03 (docs/model_card.md, run pt4) came out worse on the benchmark frames than one without,
    so it is off by default.
    """

    def __init__(self, root: str | Path, exclude=(), num_sources: int = 6, source_pool: int = 16,
                 min_sources: int = 2, depth_dir: str = "depth_gt", depth_unit_m: float = 0.001,
                 rescale_to_sfm: bool = True, min_scale_points: int = 20, label_sigma_rel: float = 0.0):
        root = Path(root)
        self.root = root
        self.label_sigma_rel = float(label_sigma_rel)
        ddir = root / depth_dir
        if not ddir.is_dir():
            raise PatchflowInputError(f"no {depth_dir} folder (sensor depth)", path=str(root), field="depth_dir")
        src = ColmapSource(path=str(root))
        spec = JobSpec(name="training", scene=src, num_source_views=min(32, source_pool),
                       max_image_size_px=16384, output=OutputSpec(store=str(root / "unused.zarr")))
        scene = read_scene(spec)
        meta = scene.meta
        self.meta = meta
        self.image_paths = list(scene.image_paths)
        self.names = list(meta.names)
        N = meta.num_views
        self.depth_paths = []
        for v, n in enumerate(self.names):
            p = ddir / n
            if not p.is_file():
                p = ddir / (Path(n).stem + ".png")
            if not p.is_file():
                raise PatchflowInputError(f"no depth map for image '{n}'", path=str(p), field="depth_dir")
            self.depth_paths.append(p)
        self.depth_unit_m = float(depth_unit_m)
        names_x = {e for e in exclude if isinstance(e, str)}
        nums_x = {int(e) for e in exclude if not isinstance(e, str)}
        self.excluded = [_is_excluded(n, names_x, nums_x) for n in self.names]
        self.num_sources = int(num_sources)
        # per-frame scale of the sensor depth to the poses' units
        self.scale = np.ones(N)
        self.has_scale = np.ones(N, dtype=bool)
        if rescale_to_sfm:
            raw = read_colmap(src, root)
            self.has_scale[:] = False
            for v in range(N):
                sel = raw.obs_point[raw.obs_view == v]
                if sel.size < min_scale_points or raw.points3d is None:
                    continue
                T = meta.cam_T_world[v]
                X = raw.points3d[sel] @ T[:3, :3].T + T[:3, 3]
                z = X[:, 2]
                uv = X @ meta.K[v].T
                u = np.rint(uv[:, 0] / np.maximum(uv[:, 2], 1e-9)).astype(np.int64)
                w_ = np.rint(uv[:, 1] / np.maximum(uv[:, 2], 1e-9)).astype(np.int64)
                H, W = (int(x) for x in meta.sizes[v])
                ok = (z > 0) & (u >= 0) & (u < W) & (w_ >= 0) & (w_ < H)
                if ok.sum() < min_scale_points:
                    continue
                d = self._raw_depth(v)[w_[ok], u[ok]]
                good = d > 0
                if good.sum() < min_scale_points:
                    continue
                self.scale[v] = float(np.median(z[ok][good] / d[good]))
                self.has_scale[v] = True
        self.plan: list[tuple[int, list[int]]] = []
        for v in range(N):
            if self.excluded[v] or not self.has_scale[v]:
                continue
            srcs = [j for j in meta.sources(v) if not self.excluded[j]][: self.num_sources]
            if len(srcs) >= min_sources:
                self.plan.append((v, srcs))
        if not self.plan:
            raise PatchflowInputError("no training reference left after the exclusion list", path=str(root),
                                      field="exclude")

    def __len__(self) -> int:
        return len(self.plan)

    def _raw_depth(self, v: int) -> np.ndarray:
        d = cv2.imread(str(self.depth_paths[v]), cv2.IMREAD_UNCHANGED)
        if d is None or d.ndim != 2:
            raise PatchflowInputError("cannot read a one-channel depth image", path=str(self.depth_paths[v]),
                                      field="depth_dir")
        H, W = (int(x) for x in self.meta.sizes[v])
        if d.shape != (H, W):
            raise PatchflowInputError(f"depth map is {d.shape[1]}x{d.shape[0]} but its image is {W}x{H}",
                                      path=str(self.depth_paths[v]), field="depth_dir")
        return d.astype(np.float64) * self.depth_unit_m

    def depth(self, v: int) -> np.ndarray:
        """(H, W) float32 depth of view v in the poses' units (0 = invalid or no scale)."""
        if not self.has_scale[v]:
            return np.zeros(tuple(int(x) for x in self.meta.sizes[v]), np.float32)
        return (self._raw_depth(v) * self.scale[v]).astype(np.float32)

    def sample_views(self, step: int, seed: int = 0) -> tuple[int, list[int]]:
        """(reference, sources) of training step `step` (a pure function of seed and step)."""
        rng = np.random.default_rng([int(seed), int(step), 41])
        return self.plan[int(rng.integers(len(self.plan)))]

    def sample(self, step: int, seed: int = 0):
        """`pipeline.pretrain.PretrainSample` (full-size reference and sources) of step `step`."""
        ref, srcs = self.sample_views(step, seed)
        views = [ref] + srcs
        imgs = [torch.from_numpy(_read_image(self.image_paths[v])).permute(2, 0, 1).float() / 255.0 for v in views]
        K = torch.from_numpy(self.meta.K[views]).float()
        T = torch.from_numpy(self.meta.cam_T_world[views]).float()
        d = torch.from_numpy(self.depth(ref))
        n = smooth_normals(d, K[0])
        d = torch.where(n.abs().sum(0) > 0, d, torch.zeros_like(d))
        sd = torch.stack([torch.from_numpy(self.depth(j)) for j in srcs])
        dr = tuple(float(x) for x in self.meta.depth_ranges[ref])
        return PretrainSample(imgs[0], torch.stack(imgs[1:]), K[0], K[1:], T[0], T[1:], d, n, sd, dr,
                              tuple(self.names[v] for v in views), depth_sigma_floor=self.label_sigma_rel)


class PseudoLabelSet:
    """(reference, sources) samples of a reconstructed job store with pseudo-labels: the pixels
    of its final-stage maps that fusion keeps with at least `min_consistent_views` agreeing
    views (2 px / 1 % / 10 degrees by default), with their depth and normal. Only those pixels
    carry a loss; the other pixels have depth 0. The sources are the store's own view
    selection (inference's). Labels are computed once and cached as
    `<cache_dir>/<view index>.npz` (default: `<store>/adapt/pseudo`).
    """

    def __init__(self, store_path: str | Path, min_consistent_views: int = 3, max_reprojection_px: float = 2.0,
                 max_relative_depth: float = 0.01, max_normal_deg: float = 10.0, num_sources: int = 6,
                 min_labelled_fraction: float = 0.01, cache_dir: str | Path | None = None, progress=None,
                 exclude=()):
        self.store_path = Path(store_path)
        try:
            store = JobStore.open(self.store_path, read_only=True)
        except Exception as e:  # noqa: BLE001 - StoreError or zarr errors
            raise PatchflowInputError(f"cannot open the job store: {e}", path=str(store_path), field="output.store") from None
        self.store = store
        if not store.scene_done():
            raise PatchflowInputError("the job store has no scene yet: run the job first", path=str(store_path),
                                      field="output.store")
        meta = store.read_scene(with_points=False)
        self.meta = meta
        stage = self._final_stage(store, meta)
        if stage is None:
            raise PatchflowInputError("the job store has no depth maps: run the job first", path=str(store_path),
                                      field="output.store")
        get_maps = map_getter(store, stage)
        fo = FusionOptions(min_consistent_views=min_consistent_views, max_reprojection_px=max_reprojection_px,
                           max_relative_depth=max_relative_depth, max_normal_deg=max_normal_deg)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.store_path / "adapt" / "pseudo"
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        names_x = {e for e in exclude if isinstance(e, str)}
        nums_x = {int(e) for e in exclude if not isinstance(e, str)}
        self.labelled: dict[int, float] = {}
        views = [v for v in range(meta.num_views) if store.maps_done(stage, v)
                 and not _is_excluded(meta.names[v], names_x, nums_x)]
        for i, v in enumerate(views):
            f = self.cache_dir / f"{v}.npz"
            if not f.is_file():
                d, n, keep = consistency_mask(v, meta, get_maps, fo)
                d = np.where(keep, d, 0).astype(np.float32)
                n = (n * keep[None]).astype(np.float32)
                tmp = f.with_name(f.name + ".tmp.npz")
                np.savez_compressed(tmp, depth=d, normal=n)
                os.replace(tmp, f)
            with np.load(f) as z:
                self.labelled[v] = float((z["depth"] > 0).mean())
            if progress is not None:
                progress(i + 1, len(views))
        self.num_sources = int(num_sources)
        self.plan: list[tuple[int, list[int]]] = []
        for v, frac in self.labelled.items():
            if frac < min_labelled_fraction:
                continue
            srcs = [j for j in meta.sources(v) if not _is_excluded(meta.names[j], names_x, nums_x)]
            srcs = srcs[: self.num_sources]
            if srcs:
                self.plan.append((v, srcs))

    @staticmethod
    def _final_stage(store, meta) -> int | None:
        for stage in range(7, -1, -1):
            if any(store.maps_done(stage, v) for v in range(meta.num_views)):
                return stage
        return None

    def __len__(self) -> int:
        return len(self.plan)

    def labels(self, v: int) -> tuple[np.ndarray, np.ndarray]:
        """(depth (H, W), normal (3, H, W)) pseudo-labels of view v (zeros where none)."""
        f = self.cache_dir / f"{v}.npz"
        if v not in self.labelled or not f.is_file():
            H, W = (int(x) for x in self.meta.sizes[v])
            return np.zeros((H, W), np.float32), np.zeros((3, H, W), np.float32)
        with np.load(f) as z:
            return z["depth"], z["normal"]

    def sample_views(self, step: int, seed: int = 0) -> tuple[int, list[int]]:
        rng = np.random.default_rng([int(seed), int(step), 43])
        return self.plan[int(rng.integers(len(self.plan)))]

    def sample(self, step: int, seed: int = 0):
        ref, srcs = self.sample_views(step, seed)
        views = [ref] + srcs
        imgs = [torch.from_numpy(np.ascontiguousarray(self.store.read_image(v))).permute(2, 0, 1).float() / 255.0
                for v in views]
        sizes = {tuple(im.shape[-2:]) for im in imgs[1:]}
        if len(sizes) != 1:
            raise PatchflowInputError("source images of one view differ in size", path=str(self.store_path),
                                      field="images")
        K = torch.from_numpy(self.meta.K[views]).float()
        T = torch.from_numpy(self.meta.cam_T_world[views]).float()
        d, n = self.labels(ref)
        sd = torch.stack([torch.from_numpy(self.labels(j)[0]) for j in srcs])
        dr = tuple(float(x) for x in self.meta.depth_ranges[ref])
        return PretrainSample(imgs[0], torch.stack(imgs[1:]), K[0], K[1:], T[0], T[1:], torch.from_numpy(d),
                              torch.from_numpy(n), sd, dr, tuple(self.meta.names[v] for v in views))


class SyntheticPretrainSource:
    """Synthetic scenes (`pipeline.train.SyntheticTrainingData`) as pre-training samples, with
    the sources' exact depths for visibility labels. Rendered lazily at (height, width)."""

    def __init__(self, seeds: list[int], height: int = 288, width: int = 384, num_sources: int = 6):
        self.options = TrainOptions(height=height, width=width, num_sources=num_sources)
        self.data = SyntheticTrainingData(self.options, seeds)

    def __len__(self) -> int:
        return len(self.data)

    def sample(self, step: int, seed: int = 0):
        o = self.options
        rng = np.random.default_rng([int(seed), int(step), 47])
        sc, pairs = self.data.scene(int(rng.integers(len(self.data))))
        r = int(rng.integers(sc.num_views))
        ranked = [int(j) for j in pairs[r] if j >= 0]
        src = choose_sources(ranked, sc.num_views, r, rng, o.num_sources, o.best_pool, o.num_best)
        ts = sample_from_arrays(sc.images, sc.K, sc.cam_T_world, sc.depth[r], sc.normal[r], [r] + src,
                                tuple(sc.depth_ranges[r]))
        sd = torch.from_numpy(np.ascontiguousarray(sc.depth[src], dtype=np.float32))
        return from_train_sample(ts, sd, tuple(f"synthetic/{j}" for j in [r] + src))


def parse_data_sources(items: list[str]) -> list[tuple[str, str, float]]:
    """'synthetic[@W]', 'rgbd:PATH[@W]', 'pseudo:STORE[@W]' -> (kind, path, weight)."""
    out = []
    for k, item in enumerate(items):
        text, weight = item, 1.0
        if "@" in item:
            text, w = item.rsplit("@", 1)
            try:
                weight = float(w)
            except ValueError:
                raise PatchflowInputError(f"'{item}': weight after @ must be a number", field=f"--pretrain-data[{k}]") from None
            if not weight > 0:
                raise PatchflowInputError(f"'{item}': weight must be > 0", field=f"--pretrain-data[{k}]")
        kind, _, path = text.partition(":")
        if kind not in ("synthetic", "rgbd", "pseudo"):
            raise PatchflowInputError(f"'{item}': kind must be synthetic, rgbd:PATH or pseudo:STORE",
                                      field=f"--pretrain-data[{k}]")
        if kind != "synthetic" and not path:
            raise PatchflowInputError(f"'{item}': {kind} needs a path ({kind}:PATH)", field=f"--pretrain-data[{k}]")
        out.append((kind, path, weight))
    return out


def augment_photometric(sample, rng: np.random.Generator, strength: float = 1.0):
    """Per-view gain, bias, per-channel colour and gamma changes, sensor noise and sometimes a
    slight blur (real photos differ in exposure and sharpness between views)."""
    if strength <= 0:
        return sample

    def one(img: "torch.Tensor") -> "torch.Tensor":
        gain = float(rng.uniform(1 - 0.25 * strength, 1 + 0.25 * strength))
        bias = float(rng.uniform(-0.06, 0.06) * strength)
        col = torch.tensor(rng.uniform(1 - 0.06 * strength, 1 + 0.06 * strength, 3), dtype=img.dtype)[:, None, None]
        gamma = float(rng.uniform(1 - 0.2 * strength, 1 + 0.2 * strength))
        x = (img.clamp(0, 1) ** gamma) * gain * col + bias
        if rng.random() < 0.3 * strength:
            k = torch.tensor([0.25, 0.5, 0.25], dtype=img.dtype)
            x = F.conv2d(F.pad(x[:, None], (1, 1, 1, 1), mode="replicate"), (k[:, None] * k[None, :])[None, None])[:, 0]
        sigma = float(rng.uniform(0, 0.02 * strength))
        g = torch.Generator()
        g.manual_seed(int(rng.integers(1 << 31)))
        x = x + torch.randn(x.shape, generator=g, dtype=x.dtype) * sigma
        return x.clamp(0, 1)

    return dataclasses.replace(sample, ref_image=one(sample.ref_image),
                               src_images=torch.stack([one(s) for s in sample.src_images]))


class PretrainMixture:
    """Weighted mixture of pre-training sources; `sample(step)` is a pure function of (seed,
    step): it picks a source by weight, draws its sample, crops the reference to the crop size
    and applies `augment_photometric`."""

    def __init__(self, sources: list[tuple[str, object, float]], crop: tuple[int, int], seed: int = 0,
                 augment: float = 1.0):
        if not sources:
            raise PatchflowInputError("no pre-training data", field="--pretrain-data")
        self.sources = sources
        w = np.array([s[2] for s in sources], dtype=np.float64)
        self.p = w / w.sum()
        self.crop = crop
        self.seed = int(seed)
        self.augment = float(augment)

    def sample(self, step: int):
        rng = np.random.default_rng([self.seed, int(step), 53])
        i = int(rng.choice(len(self.sources), p=self.p))
        smp = self.sources[i][1].sample(step, self.seed)
        smp = random_crop(smp, self.crop[0], self.crop[1], rng)
        return augment_photometric(smp, rng, self.augment), self.sources[i][0]


def build_pretrain_sources(items: list[str], exclude=(), synthetic_seeds=(0, 1, 2, 3, 4, 5, 6, 7),
                           synthetic_size=(288, 384), num_sources: int = 6) -> list[tuple[str, object, float]]:
    """Open the sources of `parse_data_sources(items)`: (label, data set, weight)."""
    out = []
    for kind, path, w in parse_data_sources(items):
        if kind == "synthetic":
            out.append(("synthetic", SyntheticPretrainSource(list(synthetic_seeds), *synthetic_size, num_sources), w))
        elif kind == "rgbd":
            out.append((f"rgbd:{Path(path).name}", RgbdSequenceSet(path, exclude=exclude, num_sources=num_sources), w))
        else:
            out.append((f"pseudo:{Path(path).name}", PseudoLabelSet(path, num_sources=num_sources), w))
    return out


class RgbdTrainingData:
    """`pipeline.train.TrainSample`s (all views one size) of an `RgbdSequenceSet` for the
    REINFORCE stage: images area-resized to options.height x options.width, depth by nearest
    neighbour (in the poses' units), normals from the resized depth (`smooth_normals`)."""

    def __init__(self, data: RgbdSequenceSet, options):
        self.data = data
        self.options = options

    def __len__(self) -> int:
        return len(self.data)

    def sample(self, step: int):
        o = self.options
        ref, srcs = self.data.sample_views(step, o.seed)
        views = [ref] + srcs[: o.num_sources]
        h, w = o.height, o.width
        imgs, Ks = [], []
        for v in views:
            img = _read_image(self.data.image_paths[v])
            H, W = img.shape[:2]
            imgs.append(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if h < H else cv2.INTER_LINEAR))
            Ks.append(scale_intrinsics(self.data.meta.K[v], w / W, h / H))
        d = cv2.resize(self.data.depth(ref), (w, h), interpolation=cv2.INTER_NEAREST)
        K = torch.from_numpy(np.stack(Ks)).float()
        dt = torch.from_numpy(d)
        n = smooth_normals(dt, K[0], radius=1)
        dt = torch.where(n.abs().sum(0) > 0, dt, torch.zeros_like(dt))
        img_t = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float() / 255.0
        T = torch.from_numpy(self.data.meta.cam_T_world[views]).float()
        dr = tuple(float(x) for x in self.data.meta.depth_ranges[ref])
        return TrainSample(img_t, K, T, dt, n, dr)
