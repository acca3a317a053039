"""REST trigger against a real `patchflow serve` (uvicorn subprocess on 127.0.0.1): auth,
field-level 422s, path confinement, body limit, 50 concurrent submissions of tiny synthetic
jobs, cancel (queued and running), no job lost across a server kill and restart, and a job whose
worker dies resumes on a fresh one."""
from __future__ import annotations

import html.parser
import json
import os
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from patchflow.pipeline.synthetic import make_scene
from patchflow.service.scenes.demo import write_colmap_scene

TOKEN = "test-token-0123456789"
FINAL = {"done", "failed", "cancelled"}
REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """`patchflow serve` in its own session; restartable on the same state folder."""

    def __init__(self, root: Path, workers: int = 2, extra_args: tuple[str, ...] = ()):
        self.root = root
        self.workers = workers
        self.extra_args = tuple(extra_args)  # more `patchflow serve` options
        self.proc: subprocess.Popen | None = None
        self.url = ""
        self.logs: list[Path] = []

    def start(self) -> None:
        port = _free_port()
        self.url = f"http://127.0.0.1:{port}"
        log = self.root / f"server-{len(self.logs)}.log"
        self.logs.append(log)
        cmd = [
            sys.executable, "-m", "patchflow", "serve", "--port", str(port),
            "--scene-root", str(self.root / "scenes"), "--store-root", str(self.root / "stores"),
            "--workers", str(self.workers), "--job-cpus", "1", "--max-request-kb", "64",
            "--cancel-grace-s", "20", "--log-level", "warning", *self.extra_args,
        ]
        env = {**os.environ, "PATCHFLOW_API_TOKEN": TOKEN}
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(cmd, cwd=str(REPO), env=env, stdout=f, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        deadline = time.time() + 120  # imports alone take long on a loaded machine
        while time.time() < deadline:
            assert self.proc.poll() is None, log.read_text()
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError("server did not start:\n" + log.read_text())

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def worker_pids(self) -> list[int]:
        out = []
        for f in (self.root / "stores" / ".patchflow-server" / "logs").glob("worker-*.pid"):
            pid = int(f.read_text())
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if b"patchflow.service.server.job_worker" in cmdline:
                out.append(pid)
        return out

    def stop(self) -> None:
        self.kill(signal.SIGTERM)
        deadline = time.time() + 20
        while self.worker_pids() and time.time() < deadline:
            time.sleep(0.2)
        for pid in self.worker_pids():  # only our own workers, by PID
            try:
                os.killpg(pid, signal.SIGKILL)
            except OSError:
                pass


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    (root / "stores").mkdir()
    scenes = root / "scenes"
    write_colmap_scene(make_scene("demo", num_views=3, height=24, width=32, seed=0), scenes / "tiny")
    write_colmap_scene(make_scene("demo", num_views=6, height=72, width=96, seed=1), scenes / "slow")
    srv = Server(root)
    srv.start()
    yield srv
    srv.stop()


def auth() -> dict:
    return {"Authorization": f"Bearer {TOKEN}"}


def submit(client: httpx.Client, spec: dict) -> str:
    """POST a job; its id (the response body in the failure message otherwise)."""
    r = client.post("/jobs", json=spec, headers=auth())
    assert r.status_code == 202, (r.status_code, r.text)
    return r.json()["id"]


def tiny_spec(name: str, store: str | None) -> dict:
    spec = {
        "name": name,
        "scene": {"type": "colmap", "path": "tiny"},
        "max_image_size_px": 32,
        "num_source_views": 2,
        "patchmatch": {"scales": [0.5, 1.0], "iterations_per_scale": [1, 1], "scorer": "ncc",
                       "fused_kernel": "off"},  # no JIT build inside the test
        "compute": {"mode": "local", "num_cpus": 1},
    }
    if store is not None:
        spec["output"] = {"store": store}
    return spec


def slow_spec(store: str) -> dict:
    return {
        "name": "slow",
        "scene": {"type": "colmap", "path": "slow"},
        "max_image_size_px": 96,
        "num_source_views": 5,
        "patchmatch": {"scales": [0.25, 0.5, 1.0], "iterations_per_scale": [16, 16, 16],
                       "scorer": "ncc", "fused_kernel": "off"},
        "output": {"store": store},
    }


def wait_final(client: httpx.Client, ids: list[str], timeout: float) -> dict[str, dict]:
    deadline = time.time() + timeout
    seen: dict[str, dict] = {}
    while time.time() < deadline:
        r = client.get("/jobs", params={"limit": 1000}, headers=auth())
        assert r.status_code == 200
        jobs = {j["id"]: j for j in r.json()["jobs"]}
        seen = {i: jobs[i] for i in ids if i in jobs}
        if len(seen) == len(ids) and all(j["state"] in FINAL for j in seen.values()):
            return seen
        time.sleep(0.5)
    states = {i: j["state"] for i, j in seen.items()}
    raise AssertionError(f"jobs not final after {timeout} s: {states}")


def test_auth_and_openapi(server):
    with httpx.Client(base_url=server.url, timeout=10) as c:
        assert c.get("/healthz").status_code == 200
        r = c.get("/jobs")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/jobs", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
        assert c.post("/jobs", json=tiny_spec("x", None)).status_code == 401
        assert c.delete("/jobs/whatever").status_code == 401
        assert c.get("/jobs", headers=auth()).status_code == 200
        assert c.get("/jobs/nope", headers=auth()).status_code == 404
        api = c.get("/openapi.json").json()
        assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/artifacts/{name}"} <= set(api["paths"])
        assert "patchflow" in c.get("/docs").text
        assert "properties" in c.get("/schema", headers=auth()).json()


class _Refs(html.parser.HTMLParser):
    """Every src/href of a page."""

    def __init__(self):
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.refs += [v for k, v in attrs if k in ("src", "href") and v]


def test_docs_render_offline(server):
    """/docs and /redoc load Swagger UI / ReDoc from this server only (no CDN), and the
    OpenAPI document types POST /jobs as a JobSpec with its error answers."""
    with httpx.Client(base_url=server.url, timeout=30) as c:
        for page in ("/docs", "/redoc"):
            r = c.get(page)
            assert r.status_code == 200 and "patchflow" in r.text
            assert "http://" not in r.text and "https://" not in r.text, r.text
            parser = _Refs()
            parser.feed(r.text)
            scripts = [u for u in parser.refs if u.endswith(".js")]
            assert scripts and all(u.startswith("/") and not u.startswith("//") for u in parser.refs), parser.refs
            for url in parser.refs:
                asset = c.get(url)
                assert asset.status_code == 200 and len(asset.content) > 1000, (url, asset.status_code)
        assert "SwaggerUIBundle" in c.get("/docs-assets/swagger-ui-bundle.js").text
        api = c.get("/openapi.json").json()
        post = api["paths"]["/jobs"]["post"]
        body = post["requestBody"]["content"]["application/json"]["schema"]
        assert body == {"$ref": "#/components/schemas/JobSpec"}
        schemas = api["components"]["schemas"]
        assert {"scene", "patchmatch", "fusion", "output"} <= set(schemas["JobSpec"]["properties"])
        assert "output" not in schemas["JobSpec"]["required"]  # the server picks a store
        for ref in json.dumps(schemas["JobSpec"]).split('"$ref": "#/components/schemas/')[1:]:
            assert ref.split('"')[0] in schemas  # every referenced part is in the document
        assert {"202", "400", "401", "409", "413", "422"} <= set(post["responses"])
        err = post["responses"]["422"]["content"]["application/json"]["schema"]["$ref"]
        assert err.endswith("/FieldErrors")
        assert "409" in api["paths"]["/jobs/{job_id}"]["delete"]["responses"]


def test_store_of_another_job_is_409(server):
    from patchflow.service.job.spec import spec_from_dict, spec_hash
    from patchflow.storage.store import JobStore

    other = tiny_spec("other", "taken.zarr")
    path = server.root / "stores" / "taken.zarr"
    spec = spec_from_dict({**other, "scene": {"type": "colmap", "path": str(server.root / "scenes" / "tiny")},
                           "output": {"store": str(path)}, "num_source_views": 1}, source="<test>")
    JobStore.create(path, spec.model_dump_json(), spec_hash=spec_hash(spec))
    # generous: the server's first store check imports the store module (torch) under load
    with httpx.Client(base_url=server.url, timeout=120) as c:
        r = c.post("/jobs", json=other, headers=auth())
        assert r.status_code == 409 and "holds a different job" in r.json()["detail"], r.text


def test_bad_spec_gets_field_errors(server):
    with httpx.Client(base_url=server.url, timeout=10) as c:
        total_before = c.get("/jobs", headers=auth()).json()["total"]  # earlier tests' jobs
        bad = tiny_spec("bad", "bad.zarr")
        bad["patchmatch"]["iterations_per_scale"] = [1]
        bad["fusion"] = {"max_normal_deg": -3}
        bad["bogus"] = 1
        r = c.post("/jobs", json=bad, headers=auth())
        assert r.status_code == 422
        fields = {e["field"] for e in r.json()["detail"]}
        assert {"patchmatch", "fusion.max_normal_deg", "bogus"} <= fields
        assert all(e["msg"] for e in r.json()["detail"])
        r = c.post("/jobs", json={"name": "x", "scene": {"type": "nope", "path": "tiny"}}, headers=auth())
        assert r.status_code == 422 and r.json()["detail"][0]["field"].startswith("scene")
        r = c.post("/jobs", content=b"{not json", headers={**auth(), "Content-Type": "application/json"})
        assert r.status_code == 422
        assert c.post("/jobs", json=[1, 2], headers=auth()).status_code == 422
        assert c.get("/jobs", params={"state": "weird"}, headers=auth()).status_code == 422
        # a scene folder that does not exist is a 400, not a queued job that fails later
        r = c.post("/jobs", json={**tiny_spec("x", None), "scene": {"type": "colmap", "path": "none"}},
                   headers=auth())
        assert r.status_code == 400
        assert c.get("/jobs", headers=auth()).json()["total"] == total_before  # none queued


def test_paths_outside_roots_are_refused(server):
    outside = server.root / "outside"
    (outside / "images").mkdir(parents=True, exist_ok=True)
    link = server.root / "scenes" / "escape"
    if not link.exists():
        link.symlink_to(outside)
    cases = [
        {"scene": {"type": "colmap", "path": "../outside"}},
        {"scene": {"type": "colmap", "path": str(outside)}},
        {"scene": {"type": "colmap", "path": "escape"}},  # symlink out of the root
        {"scene": {"type": "colmap", "path": "tiny", "images_dir": "../../outside/images"}},
        {"scene": {"type": "mvsnet", "path": "tiny", "images_dir": "images", "pair_file": "/etc/hosts"}},
        {"output": {"store": "../../x.zarr"}},
        {"output": {"store": "/tmp/patchflow-escape.zarr"}},
        {"output": {"store": "s3://bucket/x.zarr"}},
        {"output": {"store": ".patchflow-server/x.zarr"}},
    ]
    with httpx.Client(base_url=server.url, timeout=10) as c:
        for case in cases:
            spec = {**tiny_spec("esc", "ok.zarr"), **case}
            r = c.post("/jobs", json=spec, headers=auth())
            assert r.status_code == 400, (case, r.text)
            assert any(w in r.json()["detail"] for w in ("outside", "URL", "state folder"))
        assert not Path("/tmp/patchflow-escape.zarr").exists()


def test_request_size_limit(server):
    spec = tiny_spec("big", "big.zarr")
    spec["ref_views"] = [f"{i:08d}.png" for i in range(20000)]  # ~300 KB > 64 KiB limit
    with httpx.Client(base_url=server.url, timeout=10) as c:
        r = c.post("/jobs", json=spec, headers=auth())
        assert r.status_code == 413

        def chunks():  # no Content-Length: the streamed body is counted
            body = json.dumps(spec).encode()
            for i in range(0, len(body), 8192):
                yield body[i:i + 8192]

        r = c.post("/jobs", content=chunks(), headers={**auth(), "Content-Type": "application/json"})
        assert r.status_code == 413


def test_fifty_concurrent_submissions(server):
    def submit(i: int) -> httpx.Response:
        with httpx.Client(base_url=server.url, timeout=30) as c:
            # 5 stores, 10 submissions each: the server must serialise them per store, and the
            # repeats find their store complete (keeps the test short on 2 cores)
            return c.post("/jobs", json=tiny_spec(f"many{i:02d}", f"many/job{i % 5}.zarr"), headers=auth())

    with ThreadPoolExecutor(max_workers=25) as pool:
        responses = list(pool.map(submit, range(50)))
    assert [r.status_code for r in responses] == [202] * 50
    ids = [r.json()["id"] for r in responses]
    assert len(set(ids)) == 50
    assert all(r.headers["location"] == f"/jobs/{i}" for r, i in zip(responses, ids))
    with httpx.Client(base_url=server.url, timeout=30) as c:
        final = wait_final(c, ids, timeout=240)
        bad = {i: (j["state"], j["error"]) for i, j in final.items() if j["state"] != "done"}
        assert not bad, bad
        jobs = [c.get(f"/jobs/{i}", headers=auth()).json() for i in ids]
        by_store: dict[str, list[dict]] = {}
        for j in jobs:
            by_store.setdefault(j["store"], []).append(j)
        assert len(by_store) == 5
        for group in by_store.values():  # never two jobs on one store at the same time
            spans = sorted((j["started_at"], j["finished_at"]) for j in group)
            assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:]))
            computed = [j for j in group if j["summary"]["computed"]]
            assert len(computed) == 1  # the first run computed; the others found it complete
        job = next(j for j in jobs if j["store"].endswith("job3.zarr") and j["summary"]["computed"])
        assert job["progress"]["stage1"] == {"done": 3, "total": 3, "fraction": 1.0}
        assert job["timings"]["total"] > 0 and job["summary"]["ply"].endswith("job3.ply")
        arts = {a["name"]: a for a in c.get(f"/jobs/{job['id']}/artifacts", headers=auth()).json()["artifacts"]}
        assert {"job3.ply", "depth_00000.png", "depth_00002.png"} <= set(arts)
        ply = c.get(arts["job3.ply"]["url"], headers=auth())
        assert ply.status_code == 200 and ply.content.startswith(b"ply\n")
        png = c.get(arts["depth_00001.png"]["url"], headers=auth())
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
        assert c.get(f"/jobs/{job['id']}/artifacts/..%2F..%2Fetc%2Fpasswd", headers=auth()).status_code == 404
        assert c.get(f"/jobs/{job['id']}/artifacts/nothing.ply", headers=auth()).status_code == 404
        listing = c.get("/jobs", params={"state": "done", "limit": 1000}, headers=auth()).json()
        assert set(ids) <= {j["id"] for j in listing["jobs"]}


def test_cancel_running_and_queued(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        a = submit(c, slow_spec("slow.zarr"))
        # same store: must wait for `a` (never two writers on one store), so it stays queued
        b = submit(c, slow_spec("slow.zarr"))
        deadline = time.time() + 60
        while time.time() < deadline:
            ja = c.get(f"/jobs/{a}", headers=auth()).json()
            if ja["state"] == "running" and ja["progress"]:
                break
            time.sleep(0.2)
        assert ja["state"] == "running", ja
        assert c.get(f"/jobs/{b}", headers=auth()).json()["state"] == "queued"
        r = c.delete(f"/jobs/{b}", headers=auth())
        assert r.status_code == 202 and r.json()["state"] == "cancelled"
        t0 = time.time()
        r = c.delete(f"/jobs/{a}", headers=auth())
        assert r.status_code == 202 and r.json()["state"] in ("cancelling", "cancelled")
        final = wait_final(c, [a, b], timeout=30)
        assert final[a]["state"] == "cancelled" and final[b]["state"] == "cancelled"
        from patchflow.storage.store import JobStore

        # the same store state as a Ray job stopped with `patchflow cancel` (test_cluster.py)
        assert JobStore.open(final[a]["store"], read_only=True).get_state() == "cancelled"
        assert time.time() - t0 < 20  # cooperative cancel, not the kill after the grace period
        assert c.delete(f"/jobs/{a}", headers=auth()).status_code == 409


def test_a_job_is_starting_until_its_first_task_finishes(server):
    """Claimed but no task done (scene import, Ray workers and kernels starting): 'starting'
    with every stage's task count known; then 'running' once a task has finished."""
    with httpx.Client(base_url=server.url, timeout=30) as c:
        job_id = submit(c, {**slow_spec("starting.zarr"), "name": "starting"})
        seen: list[dict] = []
        deadline = time.time() + 120
        while time.time() < deadline:
            j = c.get(f"/jobs/{job_id}", headers=auth()).json()
            if not seen or seen[-1]["state"] != j["state"] or seen[-1]["progress"] != j["progress"]:
                seen.append(j)
            if j["state"] not in ("queued", "starting"):
                break
            time.sleep(0.05)
        states = [j["state"] for j in seen]
        assert "starting" in states and states[-1] == "running", states
        assert states.index("starting") < states.index("running")
        starting = [j for j in seen if j["state"] == "starting"]
        assert all(all(p["done"] == 0 for p in j["progress"].values()) for j in starting), starting
        assert any({"stage0", "stage1", "stage2", "fusion"} <= set(j["progress"]) for j in starting), starting
        assert all(p["total"] > 0 for p in starting[-1]["progress"].values())
        assert any(p["done"] > 0 for p in seen[-1]["progress"].values()), seen[-1]
        assert c.delete(f"/jobs/{job_id}", headers=auth()).status_code == 202
        wait_final(c, [job_id], timeout=60)


def test_worker_ray_takes_no_default_port(server):
    """Each worker's own Ray binds only free-picked ports, never one a Ray head started
    separately on this host needs (GCS 6379, dashboard 8265, client 10001, agent 52365), and
    keeps its session out of Ray's shared /tmp/ray (session_latest, logs) of such a head."""
    import psutil

    from patchflow.service.cluster import RAY_DEFAULT_PORTS

    with httpx.Client(base_url=server.url, timeout=10) as c:
        deadline = time.time() + 300
        while c.get("/healthz").json()["ready_workers"] < server.workers and time.time() < deadline:
            time.sleep(0.5)
    pids = server.worker_pids()
    assert len(pids) == server.workers
    for pid in pids:
        ports = set()
        raylets = []
        for p in [psutil.Process(pid)] + psutil.Process(pid).children(recursive=True):
            try:
                conns = p.net_connections(kind="tcp")
                if p.name() == "raylet":
                    raylets.append(" ".join(p.cmdline()))
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            ports |= {cn.laddr.port for cn in conns if cn.status == psutil.CONN_LISTEN}
        assert len(raylets) == 1 and "/tmp/ray/" not in raylets[0], raylets
        assert len(ports) >= 3, ports  # GCS, raylet, agent at least: the check is not vacuous
        assert not ports & set(RAY_DEFAULT_PORTS), sorted(ports & set(RAY_DEFAULT_PORTS))


def test_jobs_survive_a_server_kill_and_restart(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        before = c.get("/jobs", headers=auth()).json()["total"]
        specs = [tiny_spec(f"restart{i}", None if i % 3 == 0 else f"restart/r{i}.zarr") for i in range(6)]
        ids = [submit(c, s) for s in specs]
        deadline = time.time() + 60
        while time.time() < deadline:
            states = [c.get(f"/jobs/{i}", headers=auth()).json()["state"] for i in ids]
            if "running" in states or "starting" in states:
                break
            time.sleep(0.1)
    assert {"running", "starting"} & set(states) and "queued" in states, states
    server.kill(signal.SIGKILL)  # no shutdown hook: the database must carry the queue
    deadline = time.time() + 30
    while server.worker_pids() and time.time() < deadline:
        time.sleep(0.2)
    assert not server.worker_pids(), "workers outlived the server"
    server.workers = 1  # one cold Ray start instead of two keeps the test short
    server.start()
    with httpx.Client(base_url=server.url, timeout=30) as c:
        assert c.get("/jobs", headers=auth()).json()["total"] == before + 6
        final = wait_final(c, ids, timeout=300)  # a cold Ray start under load comes first
        assert {j["state"] for j in final.values()} == {"done"}, final
        # the restart was not the jobs' fault: it cost none of them an interruption
        assert all(j["interruptions"] == 0 and j["error"] is None for j in final.values()), final
        chosen = [final[ids[i]]["store"] for i in (0, 3)]  # left to the server: one per job
        assert len(set(chosen)) == 2 and all(Path(p).parent == server.root / "stores" for p in chosen)
        resumed = [j for j in final.values() if j["attempts"] > 1]
        assert len(resumed) >= 1 and all("restart" in (j["note"] or "") for j in resumed)


def test_jobs_db_transitions(tmp_path):
    from patchflow.service.server.jobs_db import JobsDB

    db = JobsDB(tmp_path / "jobs.sqlite")
    for i, store in enumerate(["/s/a", "/s/a", "/s/b", "/s/c"]):
        db.add(f"j{i}", f"n{i}", store, json.dumps({"i": i}))
    first = db.claim_next(set())
    assert first["id"] == "j0" and first["state"] == "running" and first["attempts"] == 1
    assert first["spec"] == {"i": 0}
    # j1 shares j0's store: skipped while that store is busy
    assert db.claim_next({"/s/a"})["id"] == "j2"
    assert first["phase"] == "starting"  # claimed, no task finished yet
    db.set_plan("j0", {"stage0": 3, "fusion": 1}, {"stage0": 1})
    assert db.get("j0")["phase"] == "starting"
    assert db.get("j0")["progress"] == {"stage0": {"done": 1, "total": 3}, "fusion": {"done": 0, "total": 1}}
    db.set_progress("j0", "stage0", 2, 3)
    assert db.get("j0")["phase"] == "running"
    assert db.get("j0")["progress"] == {"stage0": {"done": 2, "total": 3}, "fusion": {"done": 0, "total": 1}}
    db.finish("j0", "done", summary={"ok": 1})
    assert db.get("j0")["state"] == "done" and db.get("j0")["summary"] == {"ok": 1}
    db.finish("j0", "failed")  # a finished job stays finished
    assert db.get("j0")["state"] == "done"
    assert db.request_cancel("j3") == "cancelled"  # queued: at once
    assert db.request_cancel("j2") == "running" and db.get("j2")["cancel_requested"]
    assert db.request_cancel("missing") is None
    db.close()
    # a "restart": j2 (running, cancel requested) -> cancelled; j1 stays queued
    db = JobsDB(tmp_path / "jobs.sqlite")
    j1 = db.claim_next(set())
    assert j1["id"] == "j1"
    assert db.recover() == {"requeued": 1, "cancelled": 1}
    assert db.get("j1")["state"] == "queued" and "restart" in db.get("j1")["note"]
    for _ in range(3):  # server restarts are not the job's fault: they never fail it
        assert db.claim_next(set())["id"] == "j1"
        db.recover()
    j1 = db.get("j1")
    assert j1["state"] == "queued" and j1["attempts"] == 4 and j1["interruptions"] == 0
    # a worker death is counted; a server shutdown is not
    assert db.claim_next(set())["id"] == "j1"
    db.requeue("j1", "re-queued: its worker exited", interrupted=True)
    assert db.get("j1")["phase"] is None
    assert db.claim_next(set())["id"] == "j1"
    db.requeue("j1", "re-queued: the server shut down")
    assert db.get("j1")["interruptions"] == 1 and db.get("j1")["state"] == "queued"
    assert db.claim_next(set())["id"] == "j1"
    db.finish("j1", "failed", error="job failed: boom")
    jobs, total = db.list()
    assert total == 4 and [j["id"] for j in jobs] == ["j3", "j2", "j1", "j0"]
    assert db.counts() == {"done": 1, "failed": 1, "cancelled": 2}


def test_state_filter_matches_the_state_each_job_is_shown_in(tmp_path):
    """?state= selects by the state of the job JSON: 'starting' is a filter, and 'running'
    leaves out starting and cancelling jobs (all of them 'running' rows in the table)."""
    from patchflow.service.server.routes import public
    from patchflow.service.server.jobs_db import PUBLIC_STATES, JobsDB

    db = JobsDB(tmp_path / "jobs.sqlite")
    for i, name in enumerate(["done", "failed", "cancelled", "cancelling", "running", "starting",
                              "queued"]):
        db.add(name, name, f"/s/{i}", "{}")
    for name in ["done", "failed", "cancelled", "cancelling", "running", "starting"]:
        assert db.claim_next(set())["id"] == name
    db.finish("done", "done")
    db.finish("failed", "failed", error="boom")
    db.set_progress("cancelled", "stage0", 1, 2)
    db.request_cancel("cancelled")
    db.finish("cancelled", "cancelled")
    db.set_progress("running", "stage0", 1, 2)
    db.request_cancel("cancelling")  # still in its starting phase: shown as cancelling
    shown = {j["id"]: public(j, full=False)["state"] for j in db.list(limit=1000)[0]}
    assert shown == {n: n for n in shown} and len(shown) == len(PUBLIC_STATES)
    for state in PUBLIC_STATES:
        jobs, total = db.list(state=state)
        assert [j["id"] for j in jobs] == [state] and total == 1, (state, jobs)
    with pytest.raises(ValueError, match="unknown state"):
        db.list(state="weird")
    db.close()


def test_state_filter_over_http(server):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        for state in ("queued", "starting", "running", "cancelling", "done", "failed", "cancelled"):
            r = c.get("/jobs", params={"state": state, "limit": 1000}, headers=auth())
            assert r.status_code == 200, (state, r.text)
            assert all(j["state"] == state for j in r.json()["jobs"]), (state, r.json())
        r = c.get("/jobs", params={"state": "weird"}, headers=auth())
        assert r.status_code == 422 and "starting" in r.json()["detail"][0]["msg"]


def test_jobs_db_opens_a_table_of_an_older_server(tmp_path):
    import sqlite3

    from patchflow.service.server.jobs_db import JobsDB

    path = tmp_path / "old.sqlite"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT UNIQUE NOT NULL, "
                "name TEXT NOT NULL, state TEXT NOT NULL, store TEXT NOT NULL, spec_json TEXT NOT NULL, "
                "created_at REAL NOT NULL, started_at REAL, finished_at REAL, attempts INTEGER NOT NULL "
                "DEFAULT 0, cancel_requested INTEGER NOT NULL DEFAULT 0, error TEXT, summary_json TEXT, "
                "progress_json TEXT NOT NULL DEFAULT '{}', note TEXT)")
    con.execute("INSERT INTO jobs (id, name, state, store, spec_json, created_at, attempts) "
                "VALUES ('j0', 'n', 'running', '/s', '{}', 0, 3)")
    con.commit()
    con.close()
    db = JobsDB(path)
    assert db.recover() == {"requeued": 1, "cancelled": 0}  # 3 earlier runs: still re-queued
    j = db.get("j0")
    assert j["state"] == "queued" and j["interruptions"] == 0 and j["attempts"] == 3
    assert j["phase"] is None  # the column an older table lacked was added
    db.close()


def test_serve_needs_a_token(tmp_path, monkeypatch):
    from patchflow.service.commands.serve import read_token
    from patchflow.service.errors import PatchflowInputError

    monkeypatch.delenv("PATCHFLOW_API_TOKEN", raising=False)
    with pytest.raises(PatchflowInputError, match="PATCHFLOW_API_TOKEN"):
        read_token(None)
    monkeypatch.setenv("PATCHFLOW_API_TOKEN", "short")
    with pytest.raises(PatchflowInputError, match="8 characters"):
        read_token(None)
    monkeypatch.setenv("PATCHFLOW_API_TOKEN", " from-the-environment ")
    assert read_token(None) == "from-the-environment"
    f = tmp_path / "token"
    f.write_text("from-a-file-123\n")
    assert read_token(str(f)) == "from-a-file-123"
    with pytest.raises(PatchflowInputError, match="cannot read"):
        read_token(str(tmp_path / "missing"))
    r = subprocess.run([sys.executable, "-m", "patchflow", "serve", "--port", "1"], cwd=str(REPO),
                       env={k: v for k, v in os.environ.items() if k != "PATCHFLOW_API_TOKEN"},
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "error:" in r.stderr and "Traceback" not in r.stderr


def test_job_resumes_after_its_worker_dies(server):
    """SIGKILL the worker in the middle of a job: the job is re-queued (not failed), a fresh
    worker finishes it from what the store already holds."""
    spec = {**slow_spec("dies.zarr"), "name": "dies"}
    spec["patchmatch"] = {**spec["patchmatch"], "scales": [0.25, 0.5], "iterations_per_scale": [4, 4]}
    with httpx.Client(base_url=server.url, timeout=30) as c:
        job_id = submit(c, spec)
        deadline = time.time() + 120
        while time.time() < deadline:
            j = c.get(f"/jobs/{job_id}", headers=auth()).json()
            if j["state"] == "running" and any(p["done"] for p in j["progress"].values()):
                break
            time.sleep(0.1)
        assert j["state"] == "running", j
        # the job runs on one of the server's workers; an earlier test may have left the other
        # one idle: kill both, so the job's own worker is among them whichever slot it has
        pids = server.worker_pids()
        assert 1 <= len(pids) <= server.workers
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        final = wait_final(c, [job_id], timeout=300)[job_id]
        j = c.get(f"/jobs/{job_id}", headers=auth()).json()
    assert final["state"] == "done", final
    assert j["attempts"] == 2 and j["interruptions"] == 1 and "worker exited" in j["note"], j
    assert sum(j["summary"]["skipped"].values()) >= 1  # the second run reused the first's work
    assert server.worker_pids() and not set(pids) & set(server.worker_pids())


def test_worker_tells_ray_failures_from_job_errors():
    import ray.exceptions as rx

    from patchflow.service.server.job_worker import _infra_error

    assert not _infra_error(ValueError("bad pixel"))
    assert not _infra_error(rx.RayTaskError("stage_task", "tb", ValueError("bad pixel")))
    assert _infra_error(rx.WorkerCrashedError())
    assert _infra_error(rx.LocalRayletDiedError())
    assert _infra_error(rx.GetTimeoutError("slow"))
    assert _infra_error(rx.RayTaskError("stage_task", "tb", rx.WorkerCrashedError()))


def test_job_status_warns_about_an_empty_cloud(server):
    """A job whose PLY has no points (one reference view, no geometric consistency: no other
    view has maps) says so in its status, with the likely reason, in `warnings`."""
    spec = tiny_spec("lonely", "lonely.zarr")
    spec["ref_views"] = ["00000001.png"]
    spec["patchmatch"]["geometric_consistency"] = False
    spec["fusion"] = {"min_consistent_views": 2}
    with httpx.Client(base_url=server.url, timeout=30) as c:
        job_id = submit(c, spec)
        final = wait_final(c, [job_id], timeout=600)[job_id]
        assert final["state"] == "done", final
        status = c.get(f"/jobs/{job_id}", headers=auth()).json()
        assert isinstance(status["warnings"], list) and len(status["warnings"]) == 1
        w = status["warnings"][0]
        assert "0 points" in w and "scattered reference views" in w
        assert status["summary"]["warnings"] == status["warnings"]
