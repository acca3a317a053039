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

from service.errors import PatchflowInputError
from service.importer import import_scene
from service.scene import read_scene
from service.spec import load_spec, spec_hash
from storage.store import JobStore, StoreMismatchError
from tests.test_scene import make_colmap_scene, make_mvsnet_scene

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
    from service import cli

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
    from service import cli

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
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]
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
    from service import cli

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
