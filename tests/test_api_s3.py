"""REST scenes and stores on S3 (`patchflow serve --allow-s3 s3://bucket/prefix`): a real
`patchflow serve` on 127.0.0.1 (test_api's Server) against the moto S3 server of conftest's
`s3_env`; a job whose scene and store lie under an allowed prefix runs to completion, every
other URL (a sibling prefix, '..', another bucket, masks) is refused with a 400 naming the
field and the allowed prefixes. The prefix rules themselves: service/server/s3_prefixes.py."""
from __future__ import annotations

import json
import os
from pathlib import Path

import boto3
import httpx
import pytest

from patchflow.pipeline.synthetic import make_scene
from patchflow.service.scenes.demo import write_colmap_scene
from patchflow.service.server.s3_prefixes import allowed_prefix, normalise_s3_url
from tests.conftest import S3_BUCKET as BUCKET
from tests.test_api import Server, auth, tiny_spec, wait_final

ALLOWED = f"s3://{BUCKET}/team-a"


@pytest.mark.parametrize("url, expected", [
    (f"s3://{BUCKET}/team-a", ALLOWED),
    (f"s3://{BUCKET}/team-a/", ALLOWED),
    (f"s3://{BUCKET}/team-a/scenes/x", ALLOWED),
    (f"s3://{BUCKET}/team-ab/x", None),  # a longer sibling segment, not a sub-prefix
    (f"s3://{BUCKET}/team", None),
    (f"s3://{BUCKET}/other/team-a", None),
    (f"s3://{BUCKET}x/team-a/x", None),
    ("s3://another-bucket/team-a/x", None),
])
def test_prefixes_match_on_whole_segments(url, expected):
    assert allowed_prefix(url, (ALLOWED,)) == expected


@pytest.mark.parametrize("url", [
    f"s3://{BUCKET}/team-a/../team-b/x.zarr",
    f"s3://{BUCKET}/team-a/./x.zarr",
    f"s3://{BUCKET}/team-a//x.zarr",
    f"s3://{BUCKET}/team-a/%2e%2e/x.zarr",
    f"s3://{BUCKET}/team-a/x.zarr?versionId=1",
    f"s3://{BUCKET}/team-a\\..\\x.zarr",
    f"S3://{BUCKET}/team-a/x.zarr",
    f"s3a://{BUCKET}/team-a/x.zarr",
    "s3://Bad_Bucket/team-a",
    "s3://",
])
def test_tricky_urls_are_refused(url):
    with pytest.raises(ValueError):
        allowed_prefix(url, (ALLOWED,))


def test_normalised_spelling():
    assert normalise_s3_url(f"s3://{BUCKET}/a/b/") == f"s3://{BUCKET}/a/b"
    assert normalise_s3_url(f"s3://{BUCKET}/") == f"s3://{BUCKET}"


@pytest.fixture(scope="module")
def s3_server(s3_env, tmp_path_factory):
    """One server allowing ALLOWED (twice spelled, once with a trailing '/'), with a tiny
    synthetic COLMAP scene uploaded under ALLOWED/scenes/tiny."""
    root = tmp_path_factory.mktemp("api_s3")
    (root / "stores").mkdir()
    (root / "scenes").mkdir()
    local = root / "tiny_local"
    write_colmap_scene(make_scene("demo", num_views=3, height=24, width=32, seed=0), local)
    s3 = boto3.client("s3", endpoint_url=s3_env["AWS_ENDPOINT_URL"])
    for f in sorted(local.rglob("*")):
        if f.is_file():
            s3.upload_file(str(f), BUCKET, f"team-a/scenes/tiny/{f.relative_to(local).as_posix()}")
    os.environ["PATCHFLOW_SCENE_CACHE"] = str(root / "scene_cache")  # the workers inherit it
    srv = Server(root, workers=1, extra_args=("--allow-s3", ALLOWED, "--allow-s3", ALLOWED + "/"))
    try:
        srv.start()
        yield srv
    finally:
        srv.stop()
        os.environ.pop("PATCHFLOW_SCENE_CACHE", None)


def _s3_spec(name: str, scene: str, store: str) -> dict:
    return {**tiny_spec(name, store), "scene": {"type": "colmap", "path": scene}}


def test_job_with_allowed_s3_scene_and_store_runs(s3_server):
    from patchflow.storage.store import JobStore

    store = f"{ALLOWED}/stores/tiny.zarr/"  # normalised by the server
    spec = _s3_spec("s3job", f"{ALLOWED}/scenes/tiny", store)
    with httpx.Client(base_url=s3_server.url, timeout=60) as c:
        r = c.post("/jobs", json=spec, headers=auth())
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        assert r.json()["store"] == store.rstrip("/")
        final = wait_final(c, [job_id], timeout=300)[job_id]
        assert final["state"] == "done", final
        job = c.get(f"/jobs/{job_id}", headers=auth()).json()
    assert job["spec"]["scene"]["path"] == f"{ALLOWED}/scenes/tiny"  # the URL, not the mirror
    assert job["summary"]["computed"]["stage1"] == 3
    saved = JobStore.open(store.rstrip("/"), read_only=True)
    assert saved.get_state() == "done"
    views = saved.read_scene(with_points=False).ref_views
    assert len(views) == 3 and all(saved.maps_done(1, v) for v in views)  # the last stage's maps
    assert str(job["summary"]["ply"]).startswith(f"{ALLOWED}/stores/")
    assert json.loads(saved.job_json)["output"]["store"] == store.rstrip("/")
    assert not any(Path(s3_server.root, "stores").glob("*.zarr"))  # nothing written locally


def test_urls_outside_the_allowed_prefixes_are_refused(s3_server):
    scene = f"{ALLOWED}/scenes/tiny"
    cases = [  # (spec, field the 400 must name, words it must hold)
        (_s3_spec("a", f"s3://{BUCKET}/team-ab/scenes/tiny", "x.zarr"), "scene.path", ALLOWED),
        (_s3_spec("b", scene, f"s3://{BUCKET}/other/x.zarr"), "output.store", ALLOWED),
        (_s3_spec("c", scene, f"{ALLOWED}/../other/x.zarr"), "output.store", "'..'"),
        (_s3_spec("d", scene, f"s3://another-bucket/team-a/x.zarr"), "output.store", ALLOWED),
        (_s3_spec("e", f"{ALLOWED}/scenes/missing", "e.zarr"), "scene.path", "no object"),
        ({**_s3_spec("f", scene, "f.zarr"),
          "scene": {"type": "colmap", "path": scene, "images_dir": "../../other/images"}},
         "scene.images_dir", "inside the scene prefix"),
        ({**tiny_spec("g", "g.zarr"), "masks": {"path": f"{ALLOWED}/masks"}}, "masks.path", "URL"),
    ]
    with httpx.Client(base_url=s3_server.url, timeout=60) as c:
        before = c.get("/jobs", headers=auth()).json()["total"]
        for spec, field, words in cases:
            r = c.post("/jobs", json=spec, headers=auth())
            assert r.status_code == 400, (spec, r.text)
            detail = r.json()["detail"]
            assert detail.startswith(field) and words in detail, (field, detail)
        assert c.get("/jobs", headers=auth()).json()["total"] == before


def test_bad_allow_s3_prefix_is_refused_at_start(tmp_path, monkeypatch):
    from patchflow.service.commands.serve import read_allow_s3
    from patchflow.service.errors import PatchflowInputError

    monkeypatch.setenv("PATCHFLOW_ALLOW_S3", f"s3://{BUCKET}/from-env/ {ALLOWED}")
    assert read_allow_s3([ALLOWED + "/", f"s3://{BUCKET}/x"]) == (
        f"s3://{BUCKET}/from-env", ALLOWED, f"s3://{BUCKET}/x")
    with pytest.raises(PatchflowInputError) as e:
        read_allow_s3([f"s3://{BUCKET}/a/../b"])
    assert e.value.field == "--allow-s3"
    monkeypatch.setenv("PATCHFLOW_ALLOW_S3", "https://example.com/x")
    with pytest.raises(PatchflowInputError) as e:
        read_allow_s3([])
    assert e.value.field == "PATCHFLOW_ALLOW_S3"
