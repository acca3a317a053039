"""Image files (`service/scenes/images.py`): decoding any depth and channel layout to RGB uint8,
header probing without decoding, working sizes."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes import load_working_image, probe_image, read_image_rgb, read_scene, working_size
from tests.scene_builders import colmap_spec, make_colmap_scene, texture


def test_image_formats_to_rgb_uint8(tmp_path: Path):
    root = make_colmap_scene(tmp_path / "s", n=3, h=24, w=32)
    rgb = texture(24, 32, 7)
    cv2.imwrite(str(root / "images" / "im00.png"), (cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)))
    cv2.imwrite(str(root / "images" / "im01.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    scene = read_scene(colmap_spec(root))
    g = load_working_image(scene, 0)
    assert g.shape == (24, 32, 3) and g.dtype == np.uint8 and np.array_equal(g[..., 0], g[..., 2])
    c = load_working_image(scene, 1)
    np.testing.assert_array_equal(c, rgb)  # 16-bit -> 8-bit, BGR -> RGB


def test_probe_image_reads_headers_and_refuses_truncation(tmp_path: Path):
    """PNG and JPEG sizes come from their headers (equal to the decoded size); a cut file is
    refused naming it; other formats are decoded."""
    rgb = texture(37, 53, 1)
    for ext in (".png", ".jpg", ".bmp"):
        p = tmp_path / f"a{ext}"
        cv2.imwrite(str(p), rgb)
        assert probe_image(p) == (37, 53) == read_image_rgb(p).shape[:2]
    data = (tmp_path / "a.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(PatchflowInputError, match="truncated") as ei:
        probe_image(tmp_path / "cut.png")
    assert ei.value.path.endswith("cut.png")
    (tmp_path / "empty.jpg").write_bytes(b"")
    with pytest.raises(PatchflowInputError, match="empty"):
        probe_image(tmp_path / "empty.jpg")


def test_working_size_never_upsizes():
    assert working_size(2048, 3072, 768) == (512, 768)
    assert working_size(1200, 1600, 200) == (150, 200)
    assert working_size(24, 32, 1600) == (24, 32)
    assert working_size(1, 5000, 100) == (1, 100)  # never below one pixel
