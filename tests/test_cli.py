"""The `patchflow` console script: help, user errors (exit 2, no traceback), unavailable
commands, Jobs API commands against an unreachable address, and the demo end to end."""
from __future__ import annotations

import http.server
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from patchflow.service import cli
from patchflow.service.cluster import free_port

REPO = Path(__file__).resolve().parents[1]
PATCHFLOW = Path(sys.executable).with_name("patchflow")


def run_cli(*args: str, timeout: float = 120, cwd: Path | None = None, env=None):
    cmd = [str(PATCHFLOW)] if PATCHFLOW.exists() else [sys.executable, "-m", "patchflow"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=timeout,
                          cwd=cwd or REPO, env=env)


def assert_user_error(res, *needles: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert res.stderr.startswith("error: "), res.stderr
    assert "Traceback" not in res.stderr
    for n in needles:
        assert n in res.stderr, res.stderr


def test_help_lists_every_command():
    res = run_cli("--help")
    assert res.returncode == 0, res.stderr
    for name in cli.COMMANDS:
        assert f"    {name}" in res.stdout
    assert "patchflow demo" in res.stdout  # examples in the epilog
    res = subprocess.run([sys.executable, "-m", "patchflow", "run", "--help"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert res.returncode == 0
    for flag in ("--preset", "--overwrite", "--address"):
        assert flag in res.stdout


def test_no_command_prints_help_and_fails(capsys):
    assert cli.main([]) == 0
    assert "COMMAND" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["no-such-command"])
    assert e.value.code == 2


def test_missing_module_is_listed_and_says_unavailable(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "teleport", "a command whose module does not exist")
    parser = cli.build_parser()
    assert "teleport" in parser.format_help()
    assert cli.main(["teleport", "--fast", "x"]) == 1
    err = capsys.readouterr().err
    assert "teleport" in err and "unavailable" in err


def test_user_errors_exit_2_without_traceback(tmp_path):
    assert_user_error(run_cli("run", str(tmp_path / "nope.yaml")), "nope.yaml", "does not exist")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nscene: {type: colmap, path: s}\noutput: {store: o.zarr}\nnum_source_view: 3\n")
    assert_user_error(run_cli("run", str(bad)), "bad.yaml", "num_source_view")
    # store path that is a plain file: the store's StoreError, also exit 2
    (tmp_path / "scene").mkdir()
    (tmp_path / "o.zarr").write_text("not a store")
    good = tmp_path / "good.yaml"
    good.write_text("name: x\nscene: {type: colmap, path: scene}\noutput: {store: o.zarr}\n")
    assert_user_error(run_cli("run", str(good)), "o.zarr")
    assert_user_error(run_cli("run", str(good), "--preset", "turbo"), "turbo")


def assert_client_error(res, *needles: str) -> None:
    """A client-side failure: exit 1, exactly one line on stderr, no traceback."""
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for n in needles:
        assert n in res.stderr, res.stderr


def _no_ray_env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS")}


def test_jobs_commands_need_a_reachable_address(tmp_path):
    env = _no_ray_env()
    assert_user_error(run_cli("status", "raysubmit_x", env=env), "--address")
    url = f"http://127.0.0.1:{free_port()}"  # connection refused
    for cmd in ("status", "cancel", "logs"):
        assert_client_error(run_cli(cmd, "raysubmit_x", "--address", url, env=env),
                            "cannot reach", url)
    job = tmp_path / "job.yaml"
    job.write_text("name: x\nscene: {type: colmap, path: s}\noutput: {store: o.zarr}\n")
    assert_client_error(run_cli("submit", str(job), "--address", url, env=env), "cannot reach")
    for bad in ("http://127.0.0.1:notaport", "http://[::1"):  # malformed addresses
        assert_client_error(run_cli("status", "raysubmit_x", "--address", bad, env=env), bad)


class _BrokenDashboard(http.server.BaseHTTPRequestHandler):
    """Answers like a Ray dashboard whose head has no dashboard agent: the version check
    passes, job calls get HTTP 500 with the server's traceback as body (what Ray sends)."""

    BODY = ("Traceback (most recent call last):\n  File \"job_head.py\", line 1, in submit_job\n"
            "    raise ValueError(\"No available agent to submit job, please try again later.\")\n"
            "ValueError: No available agent to submit job, please try again later.\n")

    def _send(self, code: int, body: str, ctype: str = "text/plain") -> None:
        data = body.encode()
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):  # noqa: N802
        import ray

        if self.path.startswith("/api/version"):
            self._send(200, json.dumps({"version": "4", "ray_version": ray.__version__,
                                        "ray_commit": "x", "session_name": "s"}), "application/json")
        elif self.path.startswith("/api/packages/"):
            self._send(404, "not found")
        else:
            self._send(500, self.BODY)

    def do_PUT(self):  # noqa: N802
        self.rfile.read(int(self.headers.get("Content-Length") or 0))
        self._send(200, "ok")

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers.get("Content-Length") or 0))
        self._send(500, self.BODY)

    def log_message(self, *args):
        pass


def test_dashboard_500_is_one_line(tmp_path):
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _BrokenDashboard)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        (tmp_path / "scene").mkdir()
        job = tmp_path / "job.yaml"
        job.write_text("name: x\nscene: {type: colmap, path: scene}\noutput: {store: o.zarr}\n")
        env = _no_ray_env()
        res = run_cli("submit", str(job), "--address", url, env=env)
        assert_client_error(res, "could not submit the job", "HTTP 500",
                            "No available agent to submit job", "dashboard agent")
        for cmd in ("status", "logs", "cancel"):
            assert_client_error(run_cli(cmd, "raysubmit_x", "--address", url, env=env),
                                "HTTP 500", "No available agent")
    finally:
        srv.shutdown()
        srv.server_close()


def test_default_entrypoint_runs_without_an_activated_venv(tmp_path, monkeypatch):
    """The submitted command uses the submitting interpreter by absolute path, so a node
    whose PATH has no `patchflow` runs it; where that interpreter does not exist it falls back
    to `patchflow` on PATH, else it says what is missing (exit 127)."""
    from patchflow.service.commands.submit import entrypoint

    bare = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)}
    res = subprocess.run(["sh", "-c", entrypoint("--version")], capture_output=True, text=True,
                         env=bare, timeout=120)
    assert res.returncode == 0 and res.stdout.startswith("patchflow "), (res.stdout, res.stderr)

    monkeypatch.setattr(sys, "executable", str(tmp_path / "gone" / "python"))
    cmd = entrypoint("run job.json --address auto")
    res = subprocess.run(["sh", "-c", cmd], capture_output=True, text=True, env=bare, timeout=60)
    assert res.returncode == 127 and "gone/python" in res.stderr and "--entrypoint-command" in res.stderr
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "patchflow").write_text("#!/bin/sh\necho \"on PATH: $*\"\n")
    (bindir / "patchflow").chmod(0o755)
    res = subprocess.run(["sh", "-c", cmd], capture_output=True, text=True, timeout=60,
                         env={**bare, "PATH": f"{bindir}:/usr/bin:/bin"})
    assert res.returncode == 0 and res.stdout.strip() == "on PATH: run job.json --address auto"
    assert entrypoint("run x", "/opt/py -m patchflow") == "/opt/py -m patchflow run x"


def test_status_help_lists_exit_codes():
    res = run_cli("status", "--help")
    assert res.returncode == 0, res.stderr
    for line in ("0  SUCCEEDED", "3  FAILED", "4  STOPPED", "5  PENDING or RUNNING"):
        assert line in res.stdout, res.stdout


def test_demo_end_to_end(tmp_path):
    """`patchflow demo` renders the scene, writes job.yaml, runs it, says where outputs are."""
    out = tmp_path / "demo"
    res = run_cli("demo", "--out", str(out), "--views", "4", "--size", "64x48", timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "job.yaml").is_file()
    assert (out / "scene" / "sparse").is_dir()
    store = out / "job.zarr"
    assert "point cloud:" in res.stdout and str(store) in res.stdout
    ply = Path(res.stdout.split("point cloud:")[1].split()[0])
    assert ply.is_file() and ply.stat().st_size > 100
    from patchflow.storage.store import JobStore

    s = JobStore.open(store)
    assert s.get_state() == "done"
    from patchflow.service.job.spec import load_spec

    last = len(load_spec(out / "job.yaml").patchmatch.scales) - 1
    meta = s.read_scene()
    assert len(meta.ref_views) == 4
    assert all(s.maps_done(last, v) for v in meta.ref_views)
    assert_user_error(run_cli("demo", "--out", str(out), "--size", "huge"), "--size")
