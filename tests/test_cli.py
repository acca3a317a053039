"""The `patchflow` console script: help, user errors (exit 2, no traceback), unavailable
commands, Jobs API commands against an unreachable address, and the demo end to end."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from service import cli
from service.cluster import free_port

REPO = Path(__file__).resolve().parents[1]
PATCHFLOW = Path(sys.executable).with_name("patchflow")


def run_cli(*args: str, timeout: float = 120, cwd: Path | None = None, env=None):
    cmd = [str(PATCHFLOW)] if PATCHFLOW.exists() else [sys.executable, "-m", "service.cli"]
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
    res = subprocess.run([sys.executable, "-m", "service.cli", "run", "--help"],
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


def test_jobs_commands_need_a_reachable_address(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS")}
    assert_user_error(run_cli("status", "raysubmit_x", env=env), "--address")
    url = f"http://127.0.0.1:{free_port()}"
    for cmd in ("status", "cancel", "logs"):
        assert_user_error(run_cli(cmd, "raysubmit_x", "--address", url, env=env), "cannot reach")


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
    from storage.store import JobStore

    s = JobStore.open(store)
    assert s.get_state() == "done"
    from service.spec import load_spec

    last = len(load_spec(out / "job.yaml").patchmatch.scales) - 1
    meta = s.read_scene()
    assert len(meta.ref_views) == 4
    assert all(s.maps_done(last, v) for v in meta.ref_views)
    assert_user_error(run_cli("demo", "--out", str(out), "--size", "huge"), "--size")
