"""Ray cluster helpers: the Jobs API client used by submit/status/cancel/logs, and
`LocalCluster`, a real multi-node Ray cluster on this machine for tests and benchmarks.

`PrivateRay` is the one-node Ray of a REST job worker (`patchflow serve`): `ray start --head`
on free ports with its own temp dir and token, so it never takes a port or the
`ray_current_cluster` file of another Ray on the host (Ray's `ray.init()` local mode always
binds the dashboard agent to 52365, the port a separately started head needs for job
submission). It runs in its starter's process group and dies with its starter (Linux
PR_SET_PDEATHSIG), so killing the worker's group stops it.

`LocalCluster` starts `ray start --head ... --block` and worker `ray start --address ...
--block` as subprocesses in their own process groups and temp dir, and stops exactly those
processes (and their descendants) by PID: SIGTERM, then SIGKILL after a grace period
(gcs_server may ignore SIGTERM). It never runs `ray stop`.
"""
from __future__ import annotations

import ctypes
import inspect
import json
import logging
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

from patchflow.service.errors import PatchflowClusterError, PatchflowInputError

__all__ = ["jobs_client", "resolve_address", "LocalCluster", "PrivateRay", "free_port",
           "local_ray_temp_dir", "RAY_DEFAULT_PORTS", "RAY_TMPDIR_ENV", "ray_submission_id"]

# Ports a Ray node binds by default (`ray start` / `ray.init()`): GCS, dashboard, Ray client
# server, dashboard agent. Two Ray instances on one host collide on them unless told otherwise.
RAY_DEFAULT_PORTS = (6379, 8265, 10001, 52365)

# Parent folder of the temp dirs of local Rays (`patchflow run`, `demo`); /tmp when unset.
RAY_TMPDIR_ENV = "PATCHFLOW_RAY_TMPDIR"
# Ray's AF_UNIX sockets lie at <temp dir>/session_<date>_<time>_<us>_<pid>/sockets/<name>
# (about 70 characters below the temp dir) and Linux allows 107: the parent must stay short.
_MAX_RAY_TMP_PARENT = 32


def local_ray_temp_dir() -> str:
    """A new, private folder for the session files (sockets, logs) of one local Ray, so a run
    never writes into /tmp/ray beside another Ray of the user: `pfr*` under
    $PATCHFLOW_RAY_TMPDIR, else /tmp. The caller removes it after ray.shutdown().

    Raises PatchflowInputError naming PATCHFLOW_RAY_TMPDIR when that folder is not an absolute
    path of at most 32 characters (Ray's socket paths would exceed the AF_UNIX limit).
    """
    parent = os.environ.get(RAY_TMPDIR_ENV) or "/tmp"
    if not os.path.isabs(parent) or len(parent.rstrip("/")) > _MAX_RAY_TMP_PARENT:
        raise PatchflowInputError(
            f"must be an absolute folder of at most {_MAX_RAY_TMP_PARENT} characters (Ray's "
            f"socket paths inside it are limited to 107 bytes): {parent!r}", field=RAY_TMPDIR_ENV)
    try:
        os.makedirs(parent, exist_ok=True)
        return tempfile.mkdtemp(prefix="pfr", dir=parent)
    except OSError as err:
        raise PatchflowInputError(f"cannot create a Ray temp folder here: {err}", path=parent,
                                  field=RAY_TMPDIR_ENV) from None


# ----------------------------------------------------------------------------- Jobs API
def ray_submission_id() -> str | None:
    """The Ray Jobs submission id when this process is the driver of a submitted job (what
    `patchflow submit` printed; Ray's job supervisor passes it in the job config of the
    driver's environment), else None."""
    try:
        config = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR") or "{}")
        job_id = (config.get("metadata") or {}).get("job_submission_id")
    except (ValueError, AttributeError):
        return None
    return str(job_id) if job_id else None


def resolve_address(address: str | None) -> str:
    """The dashboard (Jobs API) address: the argument, else $RAY_API_SERVER_ADDRESS/$RAY_ADDRESS."""
    addr = address or os.environ.get("RAY_API_SERVER_ADDRESS") or os.environ.get("RAY_ADDRESS")
    if not addr:
        raise PatchflowInputError(
            "no Ray cluster address: pass --address http://HEAD:8265 (the head's dashboard port) "
            "or set RAY_API_SERVER_ADDRESS",
            field="--address",
        )
    if "://" not in addr:
        addr = "http://" + addr
    return addr


def _one_line(err: BaseException) -> str:
    """The gist of a Jobs API client error as one line: the HTTP status and the last line of a
    server-side traceback (the dashboard sends its Python traceback as the body of a 500)."""
    text = str(err).strip()
    status = ""
    m = re.match(r"Request failed with status code (\d+):\s*(.*)", text, re.S)
    if m:
        status, text = m.group(1), m.group(2).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        gist = type(err).__name__
    elif "Traceback (most recent call last)" in text:
        tail = [ln for ln in lines if ln not in (".",)]
        gist = tail[-1] if tail else lines[-1]
    else:
        gist = " ".join(lines)
    gist = gist.rstrip(".").strip() or type(err).__name__
    if len(gist) > 300:
        gist = gist[:297] + "..."
    return f"HTTP {status}: {gist}" if status else gist


def _auth_message(addr: str, err: BaseException) -> str:
    text = str(err)
    if "403" in text or "Authentication failed" in text:
        return (f"the Ray cluster at {addr} rejected the token (403): check RAY_AUTH_TOKEN "
                "(or RAY_AUTH_TOKEN_PATH) against the cluster's token")
    return (f"the Ray cluster at {addr} needs a token (401): export RAY_AUTH_MODE=token and "
            "RAY_AUTH_TOKEN=<the cluster's token> (or RAY_AUTH_TOKEN_PATH)")


def _is_auth_error(err: BaseException) -> bool:
    try:
        from ray.exceptions import AuthenticationError  # noqa: PLC0415 - see jobs_client
    except ImportError:  # pragma: no cover - older Ray
        return False
    return isinstance(err, AuthenticationError)


def jobs_client(address: str | None):
    """A `JobSubmissionClient` for the cluster's dashboard; PatchflowClusterError (one line)
    when it cannot be reached, the address is malformed or the cluster refuses the client."""
    from ray.job_submission import JobSubmissionClient  # noqa: PLC0415 - Ray only for a cluster (CLI start-up)

    # Ray's client logs each package upload at INFO on stderr; keep stderr for our own lines.
    for name in ("ray", "ray.dashboard.modules.dashboard_sdk", "ray._private.runtime_env.packaging"):
        logging.getLogger(name).setLevel(logging.WARNING)
    addr = resolve_address(address)
    try:
        return JobSubmissionClient(addr)
    except Exception as err:  # ConnectionError, ValueError / requests errors for a bad URL, auth
        if _is_auth_error(err):
            raise PatchflowClusterError(_auth_message(addr, err)) from None
        raise PatchflowClusterError(
            f"cannot reach the Ray Jobs API at {addr} ({type(err).__name__}: {_one_line(err)}); "
            "pass the head's dashboard address, e.g. --address http://HEAD:8265",
        ) from None


def call(fn, *args, what: str, job_id: str | None = None, **kwargs):
    """Run one Jobs API client call (`fn` a bound method of the client).

    'No such job' (HTTP 404) becomes a PatchflowInputError (exit 2); every other failure
    (connection lost or refused, authentication, an HTTP error such as the dashboard's 500
    "No available agent to submit job") a one-line PatchflowClusterError (exit 1).
    """
    owner = fn.__self__ if inspect.ismethod(fn) else (args[0] if args else None)
    addr = getattr(owner, "_address", "") or "the cluster"
    try:
        return fn(*args, **kwargs)
    except PatchflowInputError:
        raise
    except Exception as err:  # noqa: BLE001 - every client-side failure becomes one line
        text = str(err)
        if job_id is not None and isinstance(err, RuntimeError) and (
                "404" in text or "does not exist" in text or "not found" in text.lower()):
            raise PatchflowInputError(f"no Ray job with id '{job_id}' on this cluster",
                                      field="job id") from None
        if _is_auth_error(err):
            raise PatchflowClusterError(_auth_message(addr, err)) from None
        hint = ""
        if "No available agent" in text:
            hint = ("; the head's dashboard agent is not running (see the head's "
                    "logs/dashboard_agent.log; a port taken by another Ray on the host, e.g. "
                    "--dashboard-agent-listen-port, is a common cause)")
        raise PatchflowClusterError(
            f"could not {what} at {addr} ({type(err).__name__}: {_one_line(err)}){hint}"
        ) from None


def job_call(fn, job_id: str, *args, what: str = "query the job", **kwargs):
    """`call` for a request about one job: an unknown id is a PatchflowInputError."""
    return call(fn, job_id, *args, what=what, job_id=job_id, **kwargs)


# ----------------------------------------------------------------------------- local cluster
def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ray_exe() -> str:
    cand = Path(sys.executable).with_name("ray")
    return str(cand) if cand.exists() else (shutil.which("ray") or "ray")


def _children_map() -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        out.setdefault(ppid, []).append(int(d))
    return out


def descendants(pid: int) -> list[int]:
    """PIDs of all live descendants of `pid` (Linux /proc; empty elsewhere)."""
    if not os.path.isdir("/proc"):
        return []
    kids = _children_map()
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in kids.get(p, []):
            out.append(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except OSError:
        try:
            os.kill(pid, 0)
            return True
        except OSError:
            return False


def stop_process_tree(proc: subprocess.Popen, grace_s: float = 5.0, own_group: bool = True) -> None:
    """Stop a process we started and everything below it: SIGTERM, then SIGKILL.

    own_group: it was started with start_new_session=True (its group is signalled too)."""
    pids = [proc.pid] + descendants(proc.pid)
    pgid = proc.pid
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = list(dict.fromkeys(pids + descendants(proc.pid)))
        if own_group:
            try:
                os.killpg(pgid, sig)
            except OSError:
                pass
        for p in pids:
            try:
                os.kill(p, sig)
            except OSError:
                pass
        deadline = time.monotonic() + (grace_s if sig == signal.SIGTERM else 5.0)
        while time.monotonic() < deadline:
            proc.poll()
            if not any(_alive(p) for p in pids):
                break
            time.sleep(0.1)
        else:
            continue
        break
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


class LocalCluster:
    """A real Ray cluster of `num_nodes` nodes on 127.0.0.1, one `ray start` process each.

    Use as a context manager or call start()/stop(). Attributes after start: `gcs_address`
    ('127.0.0.1:PORT', for ray.init), `dashboard_url` ('http://127.0.0.1:PORT', Jobs API),
    `temp_dir`, `procs` (Popen per node), `env` (environment the nodes run with; clients
    must use it too: it carries RAY_AUTH_MODE=token and this cluster's RAY_AUTH_TOKEN).
    auth_token: None = a fresh random token; '' = token auth disabled.
    Worker processes of the nodes are children of their raylets, so `stop()` finds them.
    """

    def __init__(self, num_nodes: int = 2, num_cpus_per_node: int = 1, *, temp_dir: str | None = None,
                 env: dict[str, str] | None = None, start_timeout_s: float = 120.0,
                 auth_token: str | None = None):
        self.num_nodes = int(num_nodes)
        self.num_cpus = int(num_cpus_per_node)
        # Ray socket paths must stay short (AF_UNIX limit ~107 bytes): use a short temp root.
        self._own_tmp = temp_dir is None
        self.temp_dir = temp_dir or tempfile.mkdtemp(prefix="pfray", dir="/tmp")
        self.env = {**os.environ, **(env or {})}
        # Like a node where the submitter's virtualenv is not activated: its bin folder is not
        # on the nodes' PATH, so `patchflow submit`'s default entrypoint must not need it.
        bindir = str(Path(sys.executable).parent)
        self.env["PATH"] = os.pathsep.join(
            d for d in self.env.get("PATH", "").split(os.pathsep) if d and d != bindir
        ) or "/usr/bin:/bin"
        self.env.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        self.env.pop("RAY_ADDRESS", None)
        # `ray start` turns token auth on by itself when ~/.ray/auth_token exists (any earlier
        # local ray.init() writes one) and clients then need RAY_AUTH_MODE=token. Make it
        # explicit and private to this cluster: its own token, passed to every node and to
        # every client started with `self.env`.
        if auth_token is None:
            auth_token = secrets.token_hex(16)
        if auth_token:
            self.env["RAY_AUTH_MODE"] = "token"
            self.env["RAY_AUTH_TOKEN"] = auth_token
            self.env.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            self.env["RAY_AUTH_MODE"] = "disabled"
        self.auth_token = auth_token
        self.start_timeout_s = start_timeout_s
        self.procs: list[subprocess.Popen] = []
        self.logs: list[Path] = []
        self.port = self.dashboard_port = 0

    @property
    def gcs_address(self) -> str:
        return f"127.0.0.1:{self.port}"

    @property
    def dashboard_url(self) -> str:
        return f"http://127.0.0.1:{self.dashboard_port}"

    def _spawn(self, args: list[str], log_name: str) -> subprocess.Popen:
        log = Path(self.temp_dir) / log_name
        self.logs.append(log)
        fh = open(log, "wb")
        try:
            p = subprocess.Popen([_ray_exe(), "start", *args, "--block"], stdout=fh,
                                 stderr=subprocess.STDOUT, env=self.env, start_new_session=True,
                                 cwd=self.temp_dir)
        finally:
            fh.close()
        self.procs.append(p)
        return p

    def start(self) -> "LocalCluster":
        self.port = free_port()
        self.dashboard_port = free_port()
        common = [f"--num-cpus={self.num_cpus}", "--num-gpus=0", f"--temp-dir={self.temp_dir}",
                  "--disable-usage-stats"]
        self._spawn(["--head", f"--port={self.port}", "--node-ip-address=127.0.0.1",
                     "--dashboard-host=127.0.0.1", f"--dashboard-port={self.dashboard_port}",
                     f"--dashboard-agent-listen-port={free_port()}",
                     f"--ray-client-server-port={free_port()}", *common], "head.log")
        self._wait_nodes(1)
        for i in range(1, self.num_nodes):
            self._spawn([f"--address={self.gcs_address}", "--node-ip-address=127.0.0.1",
                         f"--dashboard-agent-listen-port={free_port()}", *common], f"worker{i}.log")
        self._wait_nodes(self.num_nodes)
        self._wait_jobs_api()
        return self

    def _check_procs(self) -> None:
        for p, log in zip(self.procs, self.logs):
            if p.poll() is not None:
                tail = log.read_text(errors="replace")[-3000:] if log.exists() else ""
                raise RuntimeError(f"ray start exited with {p.returncode}:\n{tail}")

    def _wait_nodes(self, n: int) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            self._check_procs()
            if self._count_nodes() >= n:
                return
            time.sleep(0.5)
        raise TimeoutError(f"Ray cluster did not reach {n} nodes in {self.start_timeout_s:.0f} s")

    def _count_nodes(self) -> int:
        """Alive raylets counted from the GCS with a short-lived subprocess client."""
        code = (
            "import ray,sys\n"
            f"ray.init(address='{self.gcs_address}', logging_level='ERROR', log_to_driver=False)\n"
            "print(sum(1 for n in ray.nodes() if n['Alive']))\n"
        )
        try:
            out = subprocess.run([sys.executable, "-c", code], env=self.env, capture_output=True,
                                 text=True, timeout=30)
        except subprocess.TimeoutExpired:
            return 0
        try:
            return int(out.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return 0

    def _wait_jobs_api(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            self._check_procs()
            req = urllib.request.Request(self.dashboard_url + "/api/version")
            if self.auth_token:
                req.add_header("Authorization", f"Bearer {self.auth_token}")
            try:
                with urllib.request.urlopen(req, timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                pass
            time.sleep(0.5)
        raise TimeoutError(f"Ray Jobs API at {self.dashboard_url} did not come up")

    def stop(self, grace_s: float = 5.0) -> None:
        """Stop the nodes this object started (workers first), by PID; never `ray stop`."""
        for p in reversed(self.procs):
            stop_process_tree(p, grace_s=grace_s)
        self.procs.clear()
        if self._own_tmp:
            shutil.rmtree(self.temp_dir, ignore_errors=True)

    def __enter__(self) -> "LocalCluster":
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def _die_with_parent() -> None:  # preexec_fn: runs in the child before exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the process group still carries the kill
        pass


class PrivateRay:
    """A one-node Ray on 127.0.0.1 on free ports, for one process (a REST job worker).

    start() runs `ray start --head --block` (no dashboard, its own temp dir and auth token,
    every port that has a fixed default picked free) and waits until it is up; `address` is
    then its GCS address and `env` the variables a driver needs to connect
    (RAY_AUTH_MODE/RAY_AUTH_TOKEN). The process stays in the caller's process group and gets
    SIGKILL when the caller dies. stop() stops it by PID.
    """

    def __init__(self, num_cpus: int | None = None, start_timeout_s: float = 300.0):
        self.num_cpus = num_cpus
        self.start_timeout_s = start_timeout_s
        self.temp_dir = ""
        self.port = 0
        self.proc: subprocess.Popen | None = None
        self.env: dict[str, str] = {}
        self.ports: dict[str, int] = {}

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self) -> "PrivateRay":
        self.temp_dir = tempfile.mkdtemp(prefix="pfw", dir="/tmp")  # short: AF_UNIX path limit
        token = secrets.token_hex(16)
        self.env = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token}
        env = {**os.environ, **self.env, "RAY_USAGE_STATS_ENABLED": "0"}
        for k in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH"):
            env.pop(k, None)
        self.ports = {name: free_port() for name in
                      ("port", "ray-client-server-port", "dashboard-agent-listen-port",
                       "dashboard-port")}
        self.port = self.ports["port"]
        args = [f"--{k}={v}" for k, v in self.ports.items()]
        if self.num_cpus:
            args.append(f"--num-cpus={int(self.num_cpus)}")
        log = Path(self.temp_dir) / "ray-start.log"
        with open(log, "wb") as fh:
            self.proc = subprocess.Popen(
                [_ray_exe(), "start", "--head", "--node-ip-address=127.0.0.1",
                 "--include-dashboard=false", f"--temp-dir={self.temp_dir}",
                 "--disable-usage-stats", *args, "--block"],
                stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
                cwd=self.temp_dir, preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            text = log.read_text(errors="replace") if log.exists() else ""
            if self.proc.poll() is not None:
                self.stop()
                raise RuntimeError(f"ray start exited with {self.proc.returncode}:\n{text[-3000:]}")
            if "Ray runtime started" in text:
                return self
            time.sleep(0.2)
        self.stop()
        raise TimeoutError(f"the worker's Ray did not start in {self.start_timeout_s:.0f} s")

    def stop(self, grace_s: float = 5.0) -> None:
        if self.proc is not None:
            stop_process_tree(self.proc, grace_s=grace_s, own_group=False)
            self.proc = None
        if self.temp_dir:
            shutil.rmtree(self.temp_dir, ignore_errors=True)
            self.temp_dir = ""
