"""Bad input corpus: broken COLMAP and MVSNet scenes and specs built in tmp_path.

Each case must give one PatchflowInputError naming the file and the field, through the API,
the importer (which must leave nothing marked complete in the store) and the CLI (`error: ...`
on stderr, exit code 2, no traceback).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml

from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.importer import import_scene
from patchflow.service.scenes import read_scene
from patchflow.service.job.spec import load_spec, spec_hash
from patchflow.storage.store import JobStore, StoreMismatchError
from tests.scene_builders import make_colmap_scene, make_mvsnet_scene

REPO = Path(__file__).resolve().parents[1]


def _sub(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, count))


def _image_line(root: Path, k: int = 0) -> str:
    lines = [ln for ln in (root / "sparse" / "images.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    return lines[2 * k] if 2 * k < len(lines) else ""


def _set_image_token(root: Path, k: int, idx: int, value: str) -> None:
    line = _image_line(root, k)
    tok = line.split()
    tok[idx] = value
    _sub(root / "sparse" / "images.txt", line, " ".join(tok))


# --- COLMAP cases: (id, mutate(root), file name in message, field)
def c_missing_image(r):
    (r / "images" / "im01.png").unlink()


def c_camera_id(r):
    _set_image_token(r, 1, 8, "7")


def c_nan_rotation(r):
    _set_image_token(r, 0, 1, "nan")


def c_non_unit_rotation(r):
    _set_image_token(r, 2, 1, "2.0")


def c_zero_focal(r):
    cam = r / "sparse" / "cameras.txt"
    tok = cam.read_text().splitlines()[1].split()
    _sub(cam, " ".join(tok), " ".join(tok[:4] + ["0"] + tok[5:]))


def c_negative_focal(r):
    cam = r / "sparse" / "cameras.txt"
    tok = cam.read_text().splitlines()[1].split()
    _sub(cam, " ".join(tok), " ".join(tok[:5] + ["-20"] + tok[6:]))


def c_truncated_png(r):
    p = r / "images" / "im02.png"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def c_garbage_image(r):
    (r / "images" / "im00.png").write_bytes(b"this is not an image at all" * 10)


def c_wrong_image_size(r):
    import cv2

    cv2.imwrite(str(r / "images" / "im01.png"), np.zeros((20, 30, 3), np.uint8))


def c_empty_model(r):
    (r / "sparse" / "images.txt").write_text("# IMAGE_ID ...\n")
    (r / "sparse" / "points3D.txt").write_text("")


def c_duplicate_names(r):
    line = _image_line(r, 1)
    _sub(r / "sparse" / "images.txt", line, line.replace("im01.png", "im00.png"))


def c_unknown_model(r):
    _sub(r / "sparse" / "cameras.txt", "PINHOLE", "PINHOLEX")


def c_param_count(r):
    cam = r / "sparse" / "cameras.txt"
    line = cam.read_text().splitlines()[1]
    _sub(cam, line, line + " 0.1")


def c_track_unknown_image(r):
    pts = r / "sparse" / "points3D.txt"
    line = pts.read_text().splitlines()[1]
    tok = line.split()
    tok[8] = "99"
    _sub(pts, line, " ".join(tok))


def c_obs_unknown_point(r):
    pts = r / "sparse" / "points3D.txt"
    lines = pts.read_text().splitlines()
    pts.write_text("\n".join(lines[:1] + lines[2:]) + "\n")  # drop one point that images observe


def c_no_sparse(r):
    for f in (r / "sparse").iterdir():
        f.unlink()
    (r / "sparse").rmdir()


def c_no_images_dir(r):
    for f in (r / "images").iterdir():
        f.unlink()
    (r / "images").rmdir()


def c_text_garbage(r):
    line = _image_line(r, 0)
    tok = line.split()
    tok[5] = "1.0e"
    _sub(r / "sparse" / "images.txt", line, " ".join(tok))


def c_fisheye(r):
    cam = r / "sparse" / "cameras.txt"
    line = cam.read_text().splitlines()[1]
    _sub(cam, line, "1 OPENCV_FISHEYE 32 24 28 28 16 12 0.1 0 0 0")


def c_truncated_bin(r):
    import pycolmap

    rec = pycolmap.Reconstruction(str(r / "sparse"))
    rec.write_binary(str(r / "sparse"))
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (r / "sparse" / f).unlink()
    p = r / "sparse" / "images.bin"
    p.write_bytes(p.read_bytes()[:50])


def c_no_points_no_range(r):
    (r / "sparse" / "points3D.txt").write_text("")
    lines = (r / "sparse" / "images.txt").read_text().splitlines()
    out = []
    data = [ln for ln in lines if not ln.startswith("#")]
    for k in range(0, len(data), 2):
        out += [data[k], ""]
    (r / "sparse" / "images.txt").write_text("\n".join(out) + "\n")


def c_truncated_jpeg(r):
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((24, 32, 3), 128, np.uint8))
    (r / "images" / "im01.png").write_bytes(buf.tobytes()[:-40])  # content sniffed, not the suffix


def c_colocated_cameras(r):
    for k in range(3):
        _set_image_token(r, k, 5, "0.0")  # all centres at one spot: no baseline anywhere


COLMAP_CASES: list[tuple[str, Callable, str, str]] = [
    ("missing_image", c_missing_image, "im01.png", "image"),
    ("camera_id_missing", c_camera_id, "images.txt", "CAMERA_ID"),
    ("nan_rotation", c_nan_rotation, "images.txt", "QVEC"),
    ("non_unit_rotation", c_non_unit_rotation, "images.txt", "QVEC"),
    ("zero_focal", c_zero_focal, "cameras.txt", "PARAMS"),
    ("negative_focal", c_negative_focal, "cameras.txt", "PARAMS"),
    ("truncated_png", c_truncated_png, "im02.png", "image"),
    ("garbage_image", c_garbage_image, "im00.png", "image"),
    ("truncated_jpeg", c_truncated_jpeg, "im01.png", "image"),
    ("colocated_cameras", c_colocated_cameras, "scene", "ref_views"),
    ("image_size_mismatch", c_wrong_image_size, "im01.png", "WIDTH/HEIGHT"),
    ("empty_model", c_empty_model, "images.txt", "IMAGE_ID"),
    ("duplicate_names", c_duplicate_names, "images.txt", "NAME"),
    ("unknown_model", c_unknown_model, "cameras.txt", "MODEL"),
    ("param_count", c_param_count, "cameras.txt", "PARAMS"),
    ("track_unknown_image", c_track_unknown_image, "points3D.txt", "TRACK"),
    ("observes_unknown_point", c_obs_unknown_point, "images.txt", "POINT3D_ID"),
    ("no_sparse_dir", c_no_sparse, "sparse", "scene.sparse_dir"),
    ("no_images_dir", c_no_images_dir, "images", "scene.images_dir"),
    ("bad_number", c_text_garbage, "images.txt", "TVEC"),
    ("fisheye", c_fisheye, "cameras.txt", "PARAMS"),
    ("truncated_binary", c_truncated_bin, "sparse", "scene.sparse_dir"),
    ("no_points_no_range", c_no_points_no_range, "sparse", "depth_range"),
]


# --- MVSNet cases
def m_sizes_differ(r):
    import cv2

    cv2.imwrite(str(r / "images" / "00000002.png"), np.zeros((24, 30, 3), np.uint8))


def m_pair_unknown_view(r):
    _sub(r / "pair.txt", "2 1 99", "2 9 99")


def m_pair_count(r):
    _sub(r / "pair.txt", "3\n", "4\n")


def m_rotation(r):
    _sub(r / "cams" / "00000001_cam.txt", "extrinsic\n1 0 0", "extrinsic\n1.2 0 0")


def m_nan_intrinsic(r):
    p = r / "cams" / "00000000_cam.txt"
    lines = p.read_text().splitlines()
    i = lines.index("intrinsic") + 1
    tok = lines[i].split()
    tok[0] = "nan"
    lines[i] = " ".join(tok)
    p.write_text("\n".join(lines) + "\n")


def m_zero_focal(r):
    p = r / "cams" / "00000002_cam.txt"
    lines = p.read_text().splitlines()
    i = lines.index("intrinsic") + 2
    tok = lines[i].split()
    tok[1] = "0"
    lines[i] = " ".join(tok)
    p.write_text("\n".join(lines) + "\n")


def m_missing_image(r):
    (r / "images" / "00000001.png").unlink()


def m_depth_order(r):
    _sub(r / "cams" / "00000001_cam.txt", "3.0 0.05 64 6.15", "6.0 0.05 64 3.0")


def m_cam_gap(r):
    (r / "cams" / "00000001_cam.txt").unlink()


def m_no_pair(r):
    (r / "pair.txt").unlink()


MVSNET_CASES: list[tuple[str, Callable, str, str]] = [
    ("sizes_differ", m_sizes_differ, "00000002.png", "image size"),
    ("pair_unknown_view", m_pair_unknown_view, "pair.txt", "sources"),
    ("pair_view_count", m_pair_count, "pair.txt", "view count"),
    ("non_orthonormal_rotation", m_rotation, "00000001_cam.txt", "extrinsic"),
    ("nan_intrinsic", m_nan_intrinsic, "00000000_cam.txt", "intrinsic"),
    ("zero_focal", m_zero_focal, "00000002_cam.txt", "intrinsic"),
    ("missing_image", m_missing_image, "images", "image"),
    ("depth_min_ge_max", m_depth_order, "00000001_cam.txt", "depth"),
    # Frame-numbered views (gaps) are fine; a pair.txt naming a view without a camera is not.
    ("pair_view_without_camera", m_cam_gap, "pair.txt", "view count"),
    ("no_pair_file", m_no_pair, "pair.txt", "scene.pair_file"),
]

ALL = [("colmap",) + c for c in COLMAP_CASES] + [("mvsnet",) + c for c in MVSNET_CASES]


def _build(tmp_path: Path, kind: str, mutate: Callable) -> Path:
    root = tmp_path / "scene"
    (make_colmap_scene if kind == "colmap" else make_mvsnet_scene)(root, n=3)
    mutate(root)
    return root


def _spec_file(tmp_path: Path, kind: str, root: Path, **extra) -> Path:
    f = tmp_path / "job.yaml"
    f.write_text(
        yaml.safe_dump(
            {"name": "bad", "scene": {"type": kind, "path": str(root)}, "output": {"store": "out/job.zarr"}, **extra}
        )
    )
    return f


def _assert_names(err: PatchflowInputError, fname: str, field: str) -> None:
    msg = str(err)
    assert fname in msg and fname in (err.path or ""), msg
    assert err.field == field, msg
    assert f"field '{field}'" in msg
    assert "\n" not in msg  # one clear message


def test_corpus_is_large_enough():
    assert len(ALL) >= 15
    assert len({(k, c[0]) for k, *c in ALL}) == len(ALL)


def test_good_scenes_pass(tmp_path: Path):
    for kind in ("colmap", "mvsnet"):
        root = _build(tmp_path / kind, kind, lambda r: None)
        spec = load_spec(_spec_file(tmp_path / kind, kind, root))
        assert read_scene(spec).meta.num_views == 3


@pytest.mark.parametrize("kind, case, mutate, fname, field", ALL, ids=[f"{a[0]}-{a[1]}" for a in ALL])
def test_bad_scene(tmp_path: Path, kind, case, mutate, fname, field):
    root = _build(tmp_path, kind, mutate)
    spec = load_spec(_spec_file(tmp_path, kind, root))
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(spec)
    _assert_names(ei.value, fname, field)

    # The importer validates before writing: nothing in the store is marked complete.
    store = JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash(spec))
    with pytest.raises(PatchflowInputError) as ei2:
        import_scene(spec, store)
    assert str(ei2.value) == str(ei.value)
    done = store.completed()
    assert not done["scene"] and done["images"] == [], done
    assert not any(store.image_done(v) for v in range(3))

    # The CLI entry point (in process): `error: ...` on stderr, exit code 2, no traceback.
    from patchflow.service import cli

    res = _run_cli_inprocess(cli, ["spec", "--check", str(tmp_path / "job.yaml")])
    assert res[0] == 2, res
    assert res[2].startswith("error: ") and fname in res[2] and "Traceback" not in res[2], res


def _run_cli_inprocess(cli, argv):
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


SPEC_CASES = [
    ("unknown_field", {"num_source_veiws": 3}, "num_source_veiws"),
    ("depth_min_ge_max", {"depth_range": [5.0, 2.0]}, "depth_range"),
    ("bad_bound", {"max_image_size_px": 2}, "max_image_size_px"),
    ("bad_option", {"patchmatch": {"iterations_per_scale": [8, 3]}}, "patchmatch"),
]


@pytest.mark.parametrize("case, extra, field", SPEC_CASES, ids=[c[0] for c in SPEC_CASES])
def test_bad_spec(tmp_path: Path, case, extra, field):
    root = _build(tmp_path, "colmap", lambda r: None)
    f = _spec_file(tmp_path, "colmap", root, **extra)
    with pytest.raises(PatchflowInputError) as ei:
        load_spec(f)
    _assert_names(ei.value, "job.yaml", field)
    from patchflow.service import cli

    code, _, err = _run_cli_inprocess(cli, ["spec", "--check", str(f)])
    assert code == 2 and err.startswith("error: ") and field in err and "Traceback" not in err


def test_spec_paths_that_do_not_exist(tmp_path: Path):
    f = _spec_file(tmp_path, "colmap", tmp_path / "nowhere")
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(load_spec(f))
    _assert_names(ei.value, "nowhere", "scene.path")
    root = _build(tmp_path, "colmap", lambda r: None)
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(load_spec(_spec_file(tmp_path, "colmap", root, ref_views=["im00.png", "im07.png"])))
    assert ei.value.field == "ref_views[1]" and "im07.png" in str(ei.value) and str(root) in str(ei.value)


def test_view_without_sources(tmp_path: Path):
    root = _build(tmp_path, "mvsnet", lambda r: None)
    lines = (root / "pair.txt").read_text().splitlines()
    lines[lines.index("2") + 1] = "0"  # view 2: no source views
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    meta = read_scene(load_spec(_spec_file(tmp_path, "mvsnet", root))).meta
    assert meta.ref_views == [0, 1]  # dropped from the views to reconstruct
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(load_spec(_spec_file(tmp_path, "mvsnet", root, ref_views=["00000000.png", "00000002.png"])))
    assert ei.value.field == "ref_views[1]" and "no usable source view" in str(ei.value)


def test_store_holding_a_different_job(tmp_path: Path):
    root = _build(tmp_path, "colmap", lambda r: None)
    a = load_spec(_spec_file(tmp_path, "colmap", root))
    store = JobStore.create(a.output.store, a.model_dump_json(), spec_hash(a))
    import_scene(a, store)
    assert store.scene_done() and all(store.image_done(v) for v in range(3))
    # Same job again (renamed): reopens fine.
    a2 = a.model_copy(update={"name": "renamed"})
    JobStore.create(a.output.store, a2.model_dump_json(), spec_hash(a2))
    # A different job in the same store is refused and the store is left as it was.
    b = load_spec(_spec_file(tmp_path, "colmap", root, max_image_size_px=16))
    assert b.output.store == a.output.store
    with pytest.raises(StoreMismatchError) as ei:
        JobStore.create(b.output.store, b.model_dump_json(), spec_hash(b))
    assert str(Path(b.output.store).resolve()) in str(ei.value)
    assert JobStore.open(a.output.store).scene_done()


def test_cli_subprocess_reports_bad_input(tmp_path: Path):
    """The real console script on a broken scene: `patchflow run` exits 2 with one `error:`
    line naming file and field, no traceback, and the store has nothing marked complete."""
    root = _build(tmp_path, "colmap", c_camera_id)
    f = _spec_file(tmp_path, "colmap", root)
    exe = REPO / ".venv" / "bin" / "patchflow"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "patchflow"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run(cmd + ["run", str(f)], capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert res.returncode == 2, res
    err = res.stderr.strip().splitlines()
    assert err[-1].startswith("error: ") and "images.txt" in err[-1] and "field 'CAMERA_ID'" in err[-1], res.stderr
    assert "Traceback" not in res.stderr
    store_path = tmp_path / "out" / "job.zarr"
    if store_path.exists():
        done = JobStore.open(store_path).completed()
        assert not done["scene"] and done["images"] == [], done

def test_cli_schema_and_template(tmp_path: Path):
    from patchflow.service import cli

    code, out, _ = _run_cli_inprocess(cli, ["spec", "--schema"])
    assert code == 0 and json.loads(out)["title"] == "JobSpec"
    root = _build(tmp_path, "mvsnet", lambda r: None)
    code, out, _ = _run_cli_inprocess(
        cli, ["spec", "--preset", "fast", "--scene-type", "mvsnet", "--scene", str(root), "--store", "o.zarr"]
    )
    assert code == 0
    f = tmp_path / "job.yaml"
    f.write_text(out)
    spec = load_spec(f)
    assert spec.scene.type == "mvsnet" and spec.patchmatch.iterations_per_scale == (4, 2, 1)
    code, out, err = _run_cli_inprocess(cli, ["spec", "--check", str(f)])
    assert code == 0 and "scene ok: 3 views" in out, err


# --- path confinement (issue 13 item 4): every image a job opens lies in its scene folder
def _outside_image(tmp_path: Path) -> Path:
    """A readable image of the tiny scenes' size outside the scene folder."""
    import cv2

    out = tmp_path / "outside"
    out.mkdir(exist_ok=True)
    p = out / "secret.png"
    cv2.imwrite(str(p), np.full((24, 32, 3), 77, np.uint8))
    return p


def _rename_image(root: Path, k: int, new: str) -> str:
    line = _image_line(root, k)
    old = line.split()[9]
    _sub(root / "sparse" / "images.txt", line, line.replace(old, new))
    return old


def _escapes(tmp_path: Path):
    """(id, kind, mutate(root), image named in the message, file in the message, field)."""
    secret = _outside_image(tmp_path)

    def absolute(r):
        _rename_image(r, 1, str(secret))

    def dotdot(r):
        _rename_image(r, 1, "../../outside/secret.png")

    def symlink(r):
        (r / "images" / "im01.png").unlink()
        (r / "images" / "im01.png").symlink_to(secret)

    def mvsnet_symlink(r):
        (r / "images" / "00000001.png").unlink()
        (r / "images" / "00000001.png").symlink_to(secret)

    def binary_absolute(r):
        import pycolmap

        absolute(r)
        rec = pycolmap.Reconstruction(str(r / "sparse"))
        rec.write_binary(str(r / "sparse"))
        for f in ("cameras.txt", "images.txt", "points3D.txt"):
            (r / "sparse" / f).unlink()

    return [
        ("absolute_name", "colmap", absolute, str(secret), "images.txt", "NAME"),
        ("dotdot_name", "colmap", dotdot, "../../outside/secret.png", "images.txt", "NAME"),
        ("symlinked_file", "colmap", symlink, "im01.png", "images.txt", "NAME"),
        ("absolute_name_bin", "colmap", binary_absolute, str(secret), "images.bin", "NAME"),
        ("mvsnet_symlinked_file", "mvsnet", mvsnet_symlink, "00000001.png", "00000001.png", "image"),
    ]


ESCAPE_IDS = ["absolute_name", "dotdot_name", "symlinked_file", "absolute_name_bin", "mvsnet_symlinked_file"]


@pytest.mark.parametrize("case", ESCAPE_IDS)
def test_image_outside_the_scene_folder_is_refused(tmp_path: Path, case: str):
    """An image name (COLMAP images.txt/.bin) or image file (a symlink) that resolves outside
    the scene folder: refused before it is opened, naming the image; nothing is imported; the
    CLI exits 2. Before: the absolute name was read ('done'), the '..' one said 'does not
    exist' only when the file was missing."""
    (cid, kind, mutate, image, fname, field), = [c for c in _escapes(tmp_path) if c[0] == case]
    root = _build(tmp_path, kind, mutate)
    spec = load_spec(_spec_file(tmp_path, kind, root))
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(spec)
    msg = str(ei.value)
    assert "outside the scene folder" in msg and f"image '{image}'" in msg, msg
    assert fname in (ei.value.path or "") and ei.value.field == field, msg
    from patchflow.service.scenes.paths import check_image_paths

    with pytest.raises(PatchflowInputError, match="outside the scene folder") as ei2:
        check_image_paths(spec)  # the cheap check the REST server runs at submission
    assert image in str(ei2.value)
    store = JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash(spec))
    with pytest.raises(PatchflowInputError):
        import_scene(spec, store)
    assert not store.completed()["scene"] and store.completed()["images"] == []
    from patchflow.service import cli

    code, _, err = _run_cli_inprocess(cli, ["spec", "--check", str(tmp_path / "job.yaml")])
    assert code == 2 and "outside the scene folder" in err and "Traceback" not in err, err


def test_links_inside_the_scene_and_linked_image_folders_are_fine(tmp_path: Path):
    """What confinement must not break: an image folder that is itself a link to elsewhere
    (images/ -> /big/disk/photos), a file linked to another file of the scene, and an MVSNet
    images_dir outside the scene folder given in the spec ('../dtu_scan24/images')."""
    from patchflow.service.scenes.paths import check_image_paths

    root = make_colmap_scene(tmp_path / "c", n=3)
    (tmp_path / "photos").mkdir()
    for f in (root / "images").iterdir():
        f.rename(tmp_path / "photos" / f.name)
    (root / "images").rmdir()
    (root / "images").symlink_to(tmp_path / "photos")
    (root / "extra").mkdir()
    (tmp_path / "photos" / "im02.png").rename(root / "extra" / "im02.png")
    (tmp_path / "photos" / "im02.png").symlink_to(root / "extra" / "im02.png")
    spec = load_spec(_spec_file(tmp_path, "colmap", root))
    assert read_scene(spec).meta.num_views == 3 and check_image_paths(spec) == 3

    m = make_mvsnet_scene(tmp_path / "m" / "scene", n=3)
    (m / "images").rename(tmp_path / "m" / "images")
    spec = load_spec(_spec_file(tmp_path, "mvsnet", m, scene={"type": "mvsnet", "path": str(m),
                                                              "images_dir": "../images"}))
    assert read_scene(spec).meta.num_views == 3 and check_image_paths(spec) == 3


# --- one view only, numbers for image names (issue 13 item 9)
def test_single_view_scene_says_one_view_only(tmp_path: Path):
    """Before: a model cut down to one image reported its leftover tracks (COLMAP text), or
    went on to view selection; now each reader says 'one view only'."""
    import pycolmap

    root = _build(tmp_path / "t", "colmap", lambda r: None)
    lines = (root / "sparse" / "images.txt").read_text().splitlines()
    data = [ln for ln in lines if not ln.startswith("#")]
    (root / "sparse" / "images.txt").write_text("\n".join(data[:2]) + "\n")  # image 1 only
    spec = load_spec(_spec_file(tmp_path / "t", "colmap", root))
    with pytest.raises(PatchflowInputError, match="one view only") as ei:
        read_scene(spec)
    assert ei.value.field == "IMAGE_ID" and "images.txt" in ei.value.path and "im00.png" in str(ei.value)

    root = make_colmap_scene(tmp_path / "b" / "scene", n=1)
    rec = pycolmap.Reconstruction(str(root / "sparse"))
    rec.write_binary(str(root / "sparse"))
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (root / "sparse" / f).unlink()
    with pytest.raises(PatchflowInputError, match="one view only"):
        read_scene(load_spec(_spec_file(tmp_path / "b", "colmap", root)))

    root = _build(tmp_path / "m", "mvsnet", lambda r: None)
    for i in (1, 2):
        (root / "cams" / f"{i:08d}_cam.txt").unlink()
    with pytest.raises(PatchflowInputError, match="one view only") as ei:
        read_scene(load_spec(_spec_file(tmp_path / "m", "mvsnet", root)))
    assert ei.value.field == "scene.cams_dir"
    from patchflow.service import cli

    code, _, err = _run_cli_inprocess(cli, ["spec", "--check", str(tmp_path / "m" / "job.yaml")])
    assert code == 2 and "one view only" in err


def test_integer_ref_views_say_image_names_are_expected(tmp_path: Path):
    """Before: 'Input should be a valid string'. Now the entry, the expectation and a hint."""
    root = _build(tmp_path, "mvsnet", lambda r: None)
    f = _spec_file(tmp_path, "mvsnet", root, ref_views=[3])
    with pytest.raises(PatchflowInputError) as ei:
        load_spec(f)
    assert ei.value.field == "ref_views[0]"
    assert "expected an image name such as '00000000.png'" in str(ei.value) and "got 3" in str(ei.value)
    from patchflow.service import cli

    code, _, err = _run_cli_inprocess(cli, ["spec", "--check", str(f)])
    assert code == 2 and "field 'ref_views[0]'" in err and "got 3" in err
    # A number given as a string: the scene's image of that frame is suggested.
    with pytest.raises(PatchflowInputError, match="did you mean '00000001.png'"):
        read_scene(load_spec(_spec_file(tmp_path, "mvsnet", root, ref_views=["1"])))


# --- odd strings in path fields (issue 13 item 5): a field error, never a crash or a 500
PATH_FIELDS = [  # (field, scene type, where it goes in the spec dict)
    ("scene.path", "colmap", ("scene", "path")),
    ("scene.images_dir", "colmap", ("scene", "images_dir")),
    ("scene.sparse_dir", "colmap", ("scene", "sparse_dir")),
    ("scene.images_dir", "mvsnet", ("scene", "images_dir")),
    ("scene.cams_dir", "mvsnet", ("scene", "cams_dir")),
    ("scene.pair_file", "mvsnet", ("scene", "pair_file")),
    ("output.store", "colmap", ("output", "store")),
    ("ref_views[0]", "colmap", ("ref_views", 0)),
]
ODD_STRINGS = [  # (id, value, refused by the spec)
    ("nul", "scene\x00evil", True),
    ("nul_only", "\x00", True),
    ("very_long", "d/" * 2500, True),
    ("long_name", "x" * 300 + ".png", True),
    ("empty", "", True),
    ("blank", "   ", True),
    ("newline", "a\nb", True),
    ("tab", "a\tb", True),
    ("surrogate", "a\ud800b", True),
    ("unknown_user", "~no_such_user_pf13/x", True),
    ("tilde", "~", False),
    ("unicode", "scène-日本/ü.png", False),
]


def _spec_with(kind: str, where: tuple, value) -> dict:
    d = {"name": "odd", "scene": {"type": kind, "path": "scene"}, "output": {"store": "out/o.zarr"}}
    if where[0] == "ref_views":
        d["ref_views"] = [value]
    else:
        d[where[0]] = {**d[where[0]], where[1]: value}
    return d


@pytest.mark.parametrize("field, kind, where", PATH_FIELDS, ids=[f"{f}-{k}" for f, k, _ in PATH_FIELDS])
def test_odd_strings_in_path_fields(tmp_path: Path, field, kind, where):
    """Each odd string in each path field: spec_from_dict (and load_spec of a YAML file, and
    `patchflow spec --check`) refuse it naming the field, or accept it; never another error."""
    from patchflow.service import cli
    from patchflow.service.job.spec import spec_from_dict

    for sid, value, refused in ODD_STRINGS:
        d = _spec_with(kind, where, value)
        try:
            spec_from_dict(d, base_dir=tmp_path)
        except PatchflowInputError as err:
            assert refused, (sid, str(err))
            assert err.field == field and f"field '{field}'" in str(err), (sid, str(err))
        else:
            assert not refused, (sid, "accepted")
        if sid == "surrogate":
            continue  # YAML files cannot hold a lone surrogate
        f = tmp_path / f"{sid}.yaml"
        f.write_text(yaml.safe_dump(d, allow_unicode=True), encoding="utf-8")
        code, _, err = _run_cli_inprocess(cli, ["spec", "--check", str(f), "--no-scene"])
        if refused:
            assert code == 2 and f"field '{field}'" in err and "Traceback" not in err, (sid, err)
        else:
            assert code == 0, (sid, err)


@pytest.fixture(scope="module")
def odd_server(tmp_path_factory):
    """A real `patchflow serve` (uvicorn on 127.0.0.1) over a scene root with one COLMAP and
    one MVSNet scene, plus a COLMAP scene whose images.txt names a file outside the root."""
    from tests.test_api import Server

    root = tmp_path_factory.mktemp("odd_api")
    (root / "stores").mkdir()
    make_colmap_scene(root / "scenes" / "c", n=3)
    make_mvsnet_scene(root / "scenes" / "m", n=3)
    secret = _outside_image(root)
    esc = make_colmap_scene(root / "scenes" / "escape_abs", n=3)
    _rename_image(esc, 1, str(secret))
    esc = make_colmap_scene(root / "scenes" / "escape_link", n=3)
    (esc / "images" / "im02.png").unlink()
    (esc / "images" / "im02.png").symlink_to(secret)
    srv = Server(root, workers=1)
    srv.start()
    yield srv
    srv.stop()


def _rest_spec(kind: str, where: tuple, value) -> dict:
    d = _spec_with(kind, where, value)
    if where != ("scene", "path"):
        d["scene"]["path"] = "c" if kind == "colmap" else "m"
    if where != ("output", "store"):
        d["output"] = {"store": "odd.zarr"}
    return d


def test_odd_strings_through_rest(odd_server):
    """Every odd string in every path field through the real REST server: 422 naming the
    field when the spec refuses it, 400 or 202 otherwise, never a 500 (a NUL byte in
    scene.path or output.store was a 500: 'embedded null byte')."""
    import httpx

    from tests.test_api import auth

    seen = []
    with httpx.Client(base_url=odd_server.url, timeout=30) as c:
        for field, kind, where in PATH_FIELDS:
            for sid, value, refused in ODD_STRINGS:
                body = json.dumps(_rest_spec(kind, where, value))  # ASCII: lone surrogates as \ud800
                r = c.post("/jobs", content=body, headers={**auth(), "Content-Type": "application/json"})
                seen.append((field, sid, r.status_code))
                assert r.status_code != 500, (field, sid, r.text)
                if refused:
                    assert r.status_code == 422, (field, sid, r.status_code, r.text)
                    assert field in {e["field"] for e in r.json()["detail"]}, (field, sid, r.text)
                elif r.status_code == 202:  # a valid odd name (unicode store): cancel it
                    c.delete(f"/jobs/{r.json()['id']}", headers=auth())
                else:
                    assert r.status_code == 400 and r.json()["detail"], (field, sid, r.text)
    assert len(seen) == len(PATH_FIELDS) * len(ODD_STRINGS)


def test_image_outside_the_root_through_rest(odd_server):
    """A scene under --scene-root whose images.txt names an absolute path outside it, or
    whose image file links out of it: 400 naming the image, no job queued (before: 'done')."""
    import httpx

    from tests.test_api import auth

    with httpx.Client(base_url=odd_server.url, timeout=30) as c:
        before = c.get("/jobs", headers=auth()).json()["total"]
        for scene, image in (("escape_abs", "secret.png"), ("escape_link", "im02.png")):
            spec = {"name": "esc", "scene": {"type": "colmap", "path": scene}, "output": {"store": f"{scene}.zarr"}}
            r = c.post("/jobs", json=spec, headers=auth())
            assert r.status_code == 400, r.text
            assert "outside the scene folder" in r.json()["detail"] and image in r.json()["detail"], r.text
        assert c.get("/jobs", headers=auth()).json()["total"] == before
