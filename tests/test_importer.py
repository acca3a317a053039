"""Scene import into a real job store (`service/job/importer.py`): working images written with
their done-markers, a lost image rewritten alone on resume, overwrite, changed scene refused."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes import load_working_image, read_scene
from tests.scene_builders import colmap_spec, make_colmap_scene


def test_import_scene_writes_and_resumes(tmp_path: Path):
    from patchflow.service.job.importer import import_scene
    from patchflow.service.job.spec import spec_hash
    from patchflow.storage.store import JobStore

    root = make_colmap_scene(tmp_path / "s", n=4, h=48, w=64)
    spec = colmap_spec(root, max_image_size_px=32)
    store = JobStore.create(tmp_path / "job.zarr", spec.model_dump_json(), spec_hash(spec))
    scene = read_scene(spec)
    meta = import_scene(spec, store)
    assert store.scene_done() and meta.names == scene.meta.names
    np.testing.assert_allclose(meta.K, scene.meta.K)
    for v in range(4):
        img = store.read_image(v)
        assert img.shape == (24, 32, 3) and img.dtype == np.uint8
        np.testing.assert_array_equal(img, load_working_image(scene, v))
    stamps = [store.marker("image", v)["done_at"] for v in range(4)]
    # Simulate a crash that lost image 2: the rerun rewrites only that one.
    shutil.rmtree(tmp_path / "job.zarr" / "scene" / "images" / "v00002")
    assert not store.image_done(2)
    import_scene(spec, store)
    assert store.image_done(2)
    after = [store.marker("image", v)["done_at"] for v in range(4)]
    assert after[0] == stamps[0] and after[3] == stamps[3] and after[2] != stamps[2]
    # overwrite rewrites everything
    import_scene(spec, store, overwrite=True)
    assert all(store.marker("image", v)["done_at"] > after[v] for v in range(4))
    # Scene files changed under a complete store: refused rather than mixed.
    cam = root / "sparse" / "cameras.txt"
    line = cam.read_text().splitlines()[1]
    tok = line.split()
    tok[4] = str(float(tok[4]) * 1.1)
    cam.write_text(cam.read_text().replace(line, " ".join(tok)))
    with pytest.raises(PatchflowInputError, match="differ"):
        import_scene(spec, store)
