"""`service.scenes.read_scene` end to end on the real scenes of ../shared/data: sizes, working
resolution, depth ranges, reference views by name, working images."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes import load_working_image, read_scene, working_size
from tests.conftest import require_scene
from tests.scene_builders import REAL, check_meta, real_spec


@pytest.mark.parametrize("name, kind, n, hw, hint", REAL, ids=[r[0] for r in REAL])
def test_real_scene_reads(shared_data, name, kind, n, hw, hint):
    root = require_scene(shared_data, name)
    scene = read_scene(real_spec(root, kind, max_image_size_px=400, num_source_views=5))
    meta = scene.meta
    check_meta(meta, n, 400)
    assert tuple(meta.original_sizes[0]) == hw
    assert tuple(meta.sizes[0]) == working_size(hw[0], hw[1], 400)
    assert all(p.is_file() for p in scene.image_paths)
    assert meta.ref_views == list(range(n))
    # The per-view ranges cover the scene's sparse depth span from the README.
    assert meta.depth_ranges[:, 0].min() <= hint[0] and meta.depth_ranges[:, 1].max() >= hint[1]
    assert np.median(meta.depth_ranges[:, 0]) < hint[0] * 1.2
    assert np.all(meta.pairs[:, 0] >= 0), "every view has a source"


def test_ref_views_by_name(shared_data):
    root = require_scene(shared_data, "middlebury_temple_sparse")
    spec = real_spec(root, "colmap", ref_views=["templeSR0010.png", "templeSR0003.png"], max_image_size_px=320)
    meta = read_scene(spec).meta
    assert [meta.names[i] for i in meta.ref_views] == ["templeSR0010.png", "templeSR0003.png"]
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(real_spec(root, "colmap", ref_views=["templeSR0003.jpg"]))
    assert ei.value.field == "ref_views[0]" and "templeSR0003.png" in str(ei.value)  # suggests the real name


def test_working_image_and_depth_override(shared_data):
    root = require_scene(shared_data, "middlebury_temple_sparse")
    scene = read_scene(real_spec(root, "colmap", max_image_size_px=320, depth_range=[0.4, 0.8]))
    img = load_working_image(scene, 2)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    ref = cv2.cvtColor(cv2.imread(str(scene.image_paths[2])), cv2.COLOR_BGR2RGB)
    ref = cv2.resize(ref, (320, 240), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(img, ref)
    np.testing.assert_array_equal(scene.meta.depth_ranges, np.tile([0.4, 0.8], (16, 1)))
