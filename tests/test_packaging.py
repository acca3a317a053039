"""The installed layout: one import name, `patchflow` (pyproject.toml maps the repository's
pipeline/, storage/ and service/ folders to patchflow.pipeline, .storage and .service).

The wheel holds patchflow/ and its dist-info only, with every module and data file of the three
folders; installed into a fresh virtual environment next to a distribution that owns the
top-level names `pipeline`, `storage` and `service` (PyPI has such distributions), both import,
and the `patchflow` command, `python -m patchflow` and the shipped weights work. Offline: the
wheels are built here without build isolation; dependencies come from this interpreter's
site-packages through a .pth file.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"patchflow": "patchflow", "pipeline": "patchflow/pipeline", "storage": "patchflow/storage",
           "service": "patchflow/service"}

pytest.importorskip("setuptools")


def _pip(*args: str, cwd: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", *args],
                       cwd=str(cwd), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"pip {' '.join(args)} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"


def _build_wheel(src: Path, out: Path) -> Path:
    _pip("wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src), cwd=src)
    wheels = list(out.glob("*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """patchflow's wheel, built from a copy of the sources (the checkout stays untouched)."""
    tmp = tmp_path_factory.mktemp("pfwheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for folder in FOLDERS:
        shutil.copytree(REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return _build_wheel(src, tmp / "dist")


def test_wheel_holds_only_patchflow(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    dist_info = [t for t in tops if t.endswith(".dist-info")]
    assert len(dist_info) == 1 and tops == {"patchflow", dist_info[0]}, sorted(tops)
    meta = zipfile.ZipFile(wheel).read(f"{dist_info[0]}/top_level.txt").decode().split()
    assert meta == ["patchflow"]
    entry = zipfile.ZipFile(wheel).read(f"{dist_info[0]}/entry_points.txt").decode()
    assert "patchflow = patchflow.service.cli:main" in entry
    # every module and data file of the folders, under patchflow/ (a package missing from
    # pyproject.toml's list would drop its modules silently)
    expected = set()
    for folder, prefix in FOLDERS.items():
        for p in (REPO / folder).rglob("*"):
            if p.is_file() and "__pycache__" not in p.parts and p.suffix in (".py", ".pt", ".cpp"):
                expected.add(f"{prefix}/{p.relative_to(REPO / folder).as_posix()}")
    missing = expected - set(names)
    assert not missing, f"not in the wheel: {sorted(missing)}"
    assert any(n.startswith("patchflow/pipeline/weights/") and n.endswith(".pt") for n in names)


STANDIN = {  # a distribution owning the generic names (as PyPI's `pipeline`, `service` do)
    "pyproject.toml": '[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
                      '[project]\nname = "generic-names"\nversion = "1.0"\n'
                      '[tool.setuptools]\npackages = ["pipeline", "storage", "service"]\n',
    "pipeline/__init__.py": 'WHO = "generic pipeline"\n',
    "storage/__init__.py": 'WHO = "generic storage"\n',
    "service/__init__.py": 'WHO = "generic service"\n',
}

CHECK = """
import pipeline, service, storage
print(pipeline.WHO, storage.WHO, service.WHO, sep="|")
import patchflow, patchflow.pipeline.types, patchflow.service.cli, patchflow.storage
from patchflow.pipeline.networks import load_pretrained
load_pretrained()
print(patchflow.__version__, patchflow.service.cli.__file__, sep="|")
"""


def test_side_by_side_with_generic_names(wheel, tmp_path):
    standin = tmp_path / "standin"
    for rel, text in STANDIN.items():
        (standin / rel).parent.mkdir(parents=True, exist_ok=True)
        (standin / rel).write_text(text)
    other = _build_wheel(standin, tmp_path / "dist")
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # dependencies (torch, ...) from this interpreter's path (its site-packages and what .pth
    # files add there), after the venv's own; not the checkout (its .venv, as in CI, is fine)
    deps = [p for p in sys.path if p and Path(p).is_dir() and Path(p).resolve() != REPO]
    (Path(purelib) / "_patchflow_test_deps.pth").write_text("\n".join(deps) + "\n")
    _pip("--python", str(py), "install", "--no-deps", "-q", str(wheel), str(other), cwd=tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["OMP_NUM_THREADS"] = "1"
    r = subprocess.run([str(py), "-c", CHECK], cwd=str(tmp_path), env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "generic pipeline|generic storage|generic service"
    version, cli_file = lines[-1].split("|")
    assert Path(cli_file).resolve() == (Path(purelib) / "patchflow" / "service" / "cli.py").resolve()
    for cmd in ([str(env_dir / "bin" / "patchflow"), "--help"], [str(py), "-m", "patchflow", "--help"],
                [str(py), "-m", "patchflow.service.cli", "--help"]):
        r = subprocess.run(cmd, cwd=str(tmp_path), env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stdout.startswith("usage: patchflow"), (cmd, r.stdout[:300], r.stderr[-2000:])
    r = subprocess.run([str(env_dir / "bin" / "patchflow"), "--version"], cwd=str(tmp_path), env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == f"patchflow {version}"


def test_checkout_without_install_resolves_to_the_folders(tmp_path):
    """The checkout root on sys.path and no install (a GPU box with PYTHONPATH=., benchmarks'
    sys.path insert): the checkout's patchflow/ maps patchflow.pipeline to pipeline/, and the
    folders refuse to import under their bare names (one module, one name)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    code = ("import sys; sys.path.insert(0, sys.argv[1])\n"
            "import patchflow.pipeline.camera as c, patchflow.storage, patchflow.service.job.spec\n"
            "print(c.__file__)\n"
            "for name in ('pipeline', 'storage', 'service'):\n"
            "    try:\n        __import__(name)\n    except ImportError as e:\n        print('refused:', e)\n")
    r = subprocess.run([sys.executable, "-c", code, str(REPO)], cwd=str(tmp_path), env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    out = r.stdout.splitlines()
    assert Path(out[0]).resolve() == (REPO / "pipeline" / "camera.py").resolve()
    for line, name in zip(out[1:], ("pipeline", "storage", "service"), strict=True):
        assert line.startswith(f"refused: patchflow's {name}/ folder is the package patchflow.{name}"), line
