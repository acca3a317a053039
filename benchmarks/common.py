"""Shared benchmark helpers: measured runs in fresh subprocesses, timing statistics, machine.

Owns the measurement protocol of `benchmarks/report.py`: a measured function runs in its own
Python process (so peak memory is that of one configuration: /proc/self/status VmHWM, plus the
CUDA allocator's peak on a GPU), is called once as a warm-up and then `repeats` times, and the
parent gets the wall time of every call (median, min, max). Benchmarks print figures; they are
not tests.

Child protocol: `python benchmarks/common.py --child FILE FUNC` reads a JSON object of keyword
arguments on stdin, imports FILE, calls `prepare = FUNC(**kwargs)`; `prepare` returns a
callable `run() -> dict` (the measured work). The child prints one JSON line prefixed with
`@@RESULT@@`.
"""
from __future__ import annotations

import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]
_MARK = "@@RESULT@@"


# ---------------------------------------------------------------------------------- memory
def _status_kb(key: str, pid: int | str = "self") -> int | None:
    """A `kB` field of /proc/<pid>/status (VmHWM, VmRSS), or None where /proc is absent."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_rss_mb() -> float | None:
    """Peak resident set size of this process so far (VmHWM), MiB; ru_maxrss where no /proc."""
    kb = _status_kb("VmHWM")
    if kb is None:
        try:
            import resource

            kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        except Exception:  # noqa: BLE001
            return None
    return kb / 1024.0


def rss_mb() -> float | None:
    """Current resident set size (VmRSS), MiB."""
    kb = _status_kb("VmRSS")
    return None if kb is None else kb / 1024.0


# ---------------------------------------------------------------------------------- timing
@dataclass
class Timing:
    """Wall times (seconds) of the measured calls after the warm-up."""

    values: list[float]
    warmup: list[float] = field(default_factory=list)

    @property
    def median(self) -> float:
        return float(statistics.median(self.values)) if self.values else float("nan")

    @property
    def min(self) -> float:
        return float(min(self.values)) if self.values else float("nan")

    @property
    def max(self) -> float:
        return float(max(self.values)) if self.values else float("nan")

    def scaled(self, factor: float) -> "Timing":
        """Every value times `factor` (e.g. 1 / number of views for seconds per view)."""
        return Timing([v * factor for v in self.values], [v * factor for v in self.warmup])

    def fmt(self, digits: int = 2) -> str:
        """'median [min-max]' text."""
        if not self.values:
            return "n/a"
        return f"{self.median:.{digits}f} [{self.min:.{digits}f}-{self.max:.{digits}f}]"

    def as_dict(self) -> dict:
        return {"median": self.median, "min": self.min, "max": self.max, "values": self.values,
                "warmup": self.warmup}


def time_call(fn: Callable[[], Any], repeats: int = 3, warmup: int = 1) -> tuple[Timing, Any]:
    """Call `fn` `warmup` times untimed-for-statistics, then `repeats` times timed.

    Returns (Timing, result of the last call).
    """
    if repeats < 1:
        raise ValueError("repeats must be >= 1")
    warm, vals = [], []
    out = None
    for _ in range(warmup):
        t0 = time.perf_counter()
        out = fn()
        warm.append(time.perf_counter() - t0)
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        vals.append(time.perf_counter() - t0)
    return Timing(vals, warm), out


# ---------------------------------------------------------------------------------- children
@dataclass
class Measured:
    """Outcome of one configuration measured in a subprocess."""

    ok: bool
    timing: Timing
    result: dict
    peak_rss_mb: float | None = None
    baseline_rss_mb: float | None = None
    cuda_peak_mb: float | None = None
    error: str = ""
    wall_s: float = 0.0

    @property
    def peak_mb(self) -> float | None:
        """The memory figure reported: CUDA allocator peak on a GPU, else peak host RSS."""
        return self.cuda_peak_mb if self.cuda_peak_mb is not None else self.peak_rss_mb


def run_measured(file: str | Path, func: str, kwargs: dict, *, repeats: int = 3, warmup: int = 1,
                 timeout_s: float = 3600.0, threads: int | None = None,
                 env: dict | None = None) -> Measured:
    """Measure `FILE:FUNC(**kwargs)` (see the module docstring) in a fresh Python process.

    threads: torch intra-op threads in the child (None: torch's default).
    Never raises for a failing child: returns Measured(ok=False, error=<last lines>).
    """
    payload = json.dumps({"kwargs": kwargs, "repeats": repeats, "warmup": warmup,
                          "threads": threads})
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(Path(file).resolve()), func]
    child_env = dict(os.environ)
    child_env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO), str(REPO / "benchmarks")] + ([child_env["PYTHONPATH"]] if child_env.get("PYTHONPATH") else []))
    if env:
        child_env.update(env)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, input=payload, capture_output=True, text=True, timeout=timeout_s,
                              env=child_env, cwd=str(REPO))
    except subprocess.TimeoutExpired:
        return Measured(False, Timing([]), {}, error=f"timed out after {timeout_s:.0f} s",
                        wall_s=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(_MARK):
            data = json.loads(line[len(_MARK):])
            if not data.get("ok"):
                return Measured(False, Timing([]), {}, error=data.get("error", "failed"), wall_s=wall)
            return Measured(
                True,
                Timing(data["times"], data["warmup_times"]),
                data.get("result") or {},
                peak_rss_mb=data.get("peak_rss_mb"),
                baseline_rss_mb=data.get("baseline_rss_mb"),
                cuda_peak_mb=data.get("cuda_peak_mb"),
                wall_s=wall,
            )
    tail = "\n".join((proc.stderr or proc.stdout or "").strip().splitlines()[-8:])
    return Measured(False, Timing([]), {}, error=f"child exited {proc.returncode}: {tail}", wall_s=wall)


def fixed_mmap_threshold(nbytes: int = 128 * 1024) -> bool:
    """Serve allocations >= nbytes by mmap in this process (glibc mallopt M_MMAP_THRESHOLD).

    It turns off glibc's adaptive threshold, which otherwise keeps freed large tensors in the
    heap: RSS then follows the live memory, so a peak measured after a reset belongs to the
    configuration that was measured. Same setting for every configuration. False off glibc.
    """
    try:
        import ctypes

        return bool(ctypes.CDLL("libc.so.6").mallopt(-3, int(nbytes)))  # M_MMAP_THRESHOLD
    except Exception:  # noqa: BLE001
        return False


def _child_main(file: str, func: str) -> int:
    payload = json.loads(sys.stdin.read() or "{}")
    fixed_mmap_threshold()
    out: dict[str, Any] = {"ok": False}
    try:
        if payload.get("threads"):
            import torch

            torch.set_num_threads(int(payload["threads"]))
        name = f"_bench_{Path(file).stem}"
        spec = importlib.util.spec_from_file_location(name, file)
        mod = importlib.util.module_from_spec(spec)
        assert spec.loader is not None
        sys.modules[name] = mod  # dataclasses look their module up while the file runs
        spec.loader.exec_module(mod)
        run = getattr(mod, func)(**payload.get("kwargs", {}))
        baseline = rss_mb()
        cuda = False
        try:
            import torch

            cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
        except Exception:  # noqa: BLE001
            pass
        timing, result = time_call(run, repeats=int(payload.get("repeats", 3)),
                                   warmup=int(payload.get("warmup", 1)))
        cuda_peak = None
        try:
            import torch

            if torch.cuda.is_available() and (cuda or torch.cuda.is_initialized()):
                cuda_peak = torch.cuda.max_memory_allocated() / 2**20
        except Exception:  # noqa: BLE001
            pass
        out = {"ok": True, "times": timing.values, "warmup_times": timing.warmup,
               "result": _jsonable(result), "peak_rss_mb": peak_rss_mb(),
               "baseline_rss_mb": baseline, "cuda_peak_mb": cuda_peak}
    except BaseException as e:  # noqa: BLE001 - reported to the parent
        out = {"ok": False, "error": f"{type(e).__name__}: {e}\n" + "".join(
            traceback.format_exc().splitlines(keepends=True)[-6:])}
    sys.stdout.flush()
    print(_MARK + json.dumps(out), flush=True)
    return 0


def _jsonable(x: Any) -> Any:
    """Numbers, strings, lists and dicts only (numpy scalars and arrays converted)."""
    try:
        import numpy as np
    except Exception:  # noqa: BLE001
        np = None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if np is not None and isinstance(x, np.generic):
        return x.item()
    if np is not None and isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and x != x:
        return None
    return x


# ---------------------------------------------------------------------------------- machine
def machine_info() -> dict:
    """CPU model, cores (logical, usable), memory, GPU, library versions, git commit."""
    info: dict[str, Any] = {"platform": platform.platform(), "python": platform.python_version()}
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info["cpu"] = cpu or "unknown"
    info["logical_cores"] = os.cpu_count()
    try:
        info["usable_cores"] = len(os.sched_getaffinity(0))
    except AttributeError:
        info["usable_cores"] = os.cpu_count()
    kb = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    kb = int(line.split()[1])
    except OSError:
        pass
    info["memory_gib"] = round(kb / 2**20, 1) if kb else None
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        info["load_average"] = None
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["gpu"] = ", ".join(torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count()))
        else:
            info["gpu"] = "none"
    except Exception:  # noqa: BLE001
        info["gpu"] = "unknown"
    try:
        info["git_commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                                            capture_output=True, text=True, timeout=10).stdout.strip()
    except Exception:  # noqa: BLE001
        info["git_commit"] = ""
    return info


def machine_header(info: dict | None = None) -> str:
    """Markdown lines describing the machine."""
    info = info or machine_info()
    load = info.get("load_average")
    return "\n".join([
        f"- CPU: {info.get('cpu')} ({info.get('usable_cores')} usable of "
        f"{info.get('logical_cores')} logical cores), {info.get('memory_gib')} GiB RAM",
        f"- GPU: {info.get('gpu')}",
        f"- Software: Python {info.get('python')}, torch {info.get('torch')} "
        f"({info.get('torch_threads')} threads), {info.get('platform')}",
        f"- Commit: {info.get('git_commit') or 'unknown'}; load average at start: {load}",
    ])


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        raise SystemExit(_child_main(sys.argv[2], sys.argv[3]))
    print(json.dumps(machine_info(), indent=1))
