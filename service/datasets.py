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

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import scale_intrinsics
from pipeline.train import TrainOptions, TrainSample, choose_sources, sample_from_arrays
from service.errors import PatchflowInputError
from service.scene import read_mvsnet_cam, read_pair_file

IMAGE_DIRS = ("blended_images", "images")
DEPTH_DIRS = ("rendered_depth_maps", "depths")
IMAGE_EXTS = (".jpg", ".png", ".jpeg")


def read_depth_pfm(path: Path) -> np.ndarray:
    """(H, W) float32 depth of a PFM file; non-finite or negative values become 0 (invalid)."""
    from storage.export import read_pfm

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
