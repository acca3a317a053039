"""Scene readers: COLMAP (via pycolmap) and MVSNet layouts into one `SceneMeta`.

Owns everything between the files a user points at and the working-resolution cameras:
validation of every file (bad input raises PatchflowInputError naming the file and field),
pixel-convention conversion (COLMAP's top-left pixel centre is (0.5, 0.5), patchflow's is
(0, 0)), lens undistortion of COLMAP's radial/OpenCV models into pinhole, downsizing to
`max_image_size_px`, view selection and per-view depth ranges. It writes nothing; the
importer (`service/job/importer.py`) copies the result into the store.

Modules: `images` (header probing, decoding, working size), `remote` (s3:// scenes through a
local mirror), `colmap` (text validator, binary
points reader, pycolmap reading), `mvsnet` (cam and pair files, folder layouts), `views`
(pure numerical view selection and depth ranges, `ViewSelectionOptions`), `reader`
(`read_scene`), `types` (`RawScene`, `LoadedScene`), `checks` (pose and intrinsics checks).
Image-path confinement lives in `service/scenes/paths.py` (no OpenCV, for the REST server).
"""
from __future__ import annotations

from patchflow.service.scenes.paths import IMAGE_EXTS, check_image_paths
from patchflow.service.scenes.colmap import read_colmap, read_points3d_bin, validate_colmap_text
from patchflow.service.scenes.images import (
    load_working_image,
    probe_image,
    read_image_rgb,
    verify_image_decodes,
    working_size,
)
from patchflow.service.scenes.mvsnet import read_mvsnet, read_mvsnet_cam, read_pair_file
from patchflow.service.scenes.reader import read_scene
from patchflow.service.scenes.types import LoadedScene, RawScene
from patchflow.service.scenes.views import (
    SelectionMode,
    ViewSelectionOptions,
    capture_order,
    clamp_depth_ranges,
    covisible_sources,
    geometric_scores,
    select_source_views,
    sequence_sources,
    sparse_depth_ranges,
)

__all__ = [
    "IMAGE_EXTS",
    "LoadedScene",
    "RawScene",
    "SelectionMode",
    "ViewSelectionOptions",
    "capture_order",
    "check_image_paths",
    "clamp_depth_ranges",
    "covisible_sources",
    "geometric_scores",
    "load_working_image",
    "probe_image",
    "read_colmap",
    "read_image_rgb",
    "read_mvsnet",
    "read_mvsnet_cam",
    "read_pair_file",
    "read_points3d_bin",
    "read_scene",
    "select_source_views",
    "sequence_sources",
    "sparse_depth_ranges",
    "validate_colmap_text",
    "verify_image_decodes",
    "working_size",
]
