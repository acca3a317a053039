"""Time and peak memory of the fused supporting-pixel kernels against the plain PyTorch path.

Measures the correlation and NCC scorers of `pipeline.scorers` (`make_scorer` with
fused_kernel 'off': the plain `pipeline.scoring` functions; 'on': the kernels of
`pipeline/kernels/`, C++/OpenMP on cpu, Triton on cuda), `full` calls, on random plane-sweep problems:
270x180 with S=4 sources, N=16 candidates, Q=9 supporting pixels (dilation 3), C=16 channels,
G=4 groups (the finest stage of a 540x360 job), and 800x600 (N=4 by default so the plain path
finishes in minutes on 2 cores). --k K < 8 scores adaptive-sampling supports instead (the centre
and K drawn of the 8 others, `scoring.adaptive_support_slots`, as the engine draws them at
adaptive_sampling_k=K): the scorers get them compact and pass them on as their
implementation takes them (fused CPU: the slots, so only the drawn samples are warped; plain:
dense weights with zeros). Every (size, primitive, implementation) runs in its own
subprocess: one warm-up call, then `--repeats` timed calls (median and min wall time, median
process CPU time, which a busy shared machine disturbs less than wall time); peak memory is
the rise of the peak RSS (/proc/self/status VmHWM) over the RSS before the first call (inputs
excluded), or the CUDA allocator's peak over its level before the first call. Prints a table
and the plain / fused ratios. It is a benchmark, not a test.

Usage: .venv/bin/python benchmarks/kernel_speed.py [--sizes 270x180,800x600] [--kinds corr,ncc]
       [--repeats 3] [--threads N] [--device cpu|cuda] [--n-large 4] [--k 8]
       [--impls fused,plain]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MARK = "@@KERNEL_SPEED@@"


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


def make_inputs(H: int, W: int, S: int, N: int, C: int, G: int, dilation: int, device: str, seed: int = 0):
    """Random plane-sweep problem around a slanted plane seen by S sources with ~10% baseline."""
    import torch

    from patchflow.pipeline.scoring import support_offsets

    g = torch.Generator().manual_seed(seed)
    f = 0.9 * W
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    K_src = K.expand(S, 3, 3).clone()
    T = torch.eye(4).repeat(S, 1, 1)
    for s in range(S):
        a = torch.randn(3, generator=g) * 0.05
        k = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        T[s, :3, :3] = torch.linalg.matrix_exp(k)
        T[s, :3, 3] = torch.randn(3, generator=g) * 0.3
    depth = 3.0 + torch.rand(N, H, W, generator=g) * 2.0
    nrm = torch.randn(N, 3, H, W, generator=g) * 0.3
    nrm[:, 2] = -1.0
    nrm = nrm / nrm.norm(dim=1, keepdim=True)
    offsets = support_offsets(dilation)
    weights = torch.rand(offsets.shape[0], H, W, generator=g)
    ref_feat = torch.randn(C, H, W, generator=g)
    src_feat = torch.randn(S, C, H, W, generator=g)
    ref_img = torch.rand(1, H, W, generator=g)
    src_img = torch.rand(S, 1, H, W, generator=g)
    from patchflow.pipeline.scorers import PhotometricInputs, Planes, Support, WarpGeometry

    dev = torch.device(device)
    geometry = WarpGeometry(K.to(dev), K_src.to(dev), T.to(dev))
    planes = Planes(depth.to(dev), nrm.to(dev))
    support = Support(offsets.to(dev), weights.to(dev))
    corr = PhotometricInputs(ref_feat.to(dev), src_feat.to(dev), geometry, G)
    ncc = PhotometricInputs(ref_img.to(dev), src_img.to(dev), geometry)
    return corr, ncc, planes, support


def child(cfg: dict) -> dict:
    import torch

    sys.path.insert(0, str(REPO))
    from patchflow.pipeline.kernels import unavailable_reason
    from patchflow.pipeline.options import PatchMatchOptions
    from patchflow.pipeline.scorers import make_scorer

    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    dev = cfg["device"]
    corr_in, ncc_in, planes, support = make_inputs(
        cfg["H"], cfg["W"], cfg["S"], cfg["N"], cfg["C"], cfg["G"], cfg["dilation"], dev
    )
    kind, inputs = ("correlation", corr_in) if cfg["kind"] == "corr" else ("ncc", ncc_in)
    if int(cfg.get("k", 8)) < 8:
        from patchflow.pipeline.scorers import Support
        from patchflow.pipeline.scoring import adaptive_support_slots

        slots, kept = adaptive_support_slots(support.weights, int(cfg["k"]), torch.Generator().manual_seed(1))
        support = Support(support.offsets, kept, slots=slots)
    load_s = None
    t0 = time.perf_counter()
    try:
        opts = PatchMatchOptions(fused_kernel="off" if cfg["impl"] == "plain" else "on")
        scorer = make_scorer(opts, dev, False, inputs, kind=kind)
    except RuntimeError:
        return {"error": f"fused kernel unavailable: {unavailable_reason(dev)}"}
    if cfg["impl"] != "plain":
        load_s = time.perf_counter() - t0

    def fn():
        return scorer.full(planes, support)
    cuda = torch.device(dev).type == "cuda"

    def sync():
        if cuda:
            torch.cuda.synchronize()

    with torch.no_grad():
        sync()
        rss0 = _status_kb("VmRSS")
        if cuda:
            torch.cuda.reset_peak_memory_stats()
            cuda0 = torch.cuda.memory_allocated()
        t0 = time.perf_counter()
        out = fn()
        sync()
        warm = time.perf_counter() - t0
        del out
        times, cpu = [], []
        for _ in range(int(cfg["repeats"])):
            t0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            sync()
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            del out
    res = {
        "warmup_s": warm,
        "median_s": sorted(times)[len(times) // 2] if times else warm,
        "min_s": min(times) if times else warm,
        "cpu_s": sorted(cpu)[len(cpu) // 2] if cpu else None,
        "peak_extra_mib": (_status_kb("VmHWM") - rss0) / 1024.0,
        "load_s": load_s,
        "threads": torch.get_num_threads(),
    }
    if cuda:
        res["cuda_peak_extra_mib"] = (torch.cuda.max_memory_allocated() - cuda0) / 2**20
    return res


def run_child(cfg: dict, timeout: float) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(cfg)],
        capture_output=True, text=True, env=env, timeout=timeout, cwd=REPO,
    )
    for line in proc.stdout.splitlines():
        if line.startswith(MARK):
            return json.loads(line[len(MARK):])
    return {"error": (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="270x180,800x600", help="WxH list")
    ap.add_argument("--kinds", default="corr,ncc", help="corr (correlation scorer), ncc (ncc scorer)")
    ap.add_argument("--S", type=int, default=4)
    ap.add_argument("--N", type=int, default=16, help="candidates at the sizes below 400k pixels")
    ap.add_argument("--n-large", type=int, default=4, help="candidates at sizes of 400k pixels or more")
    ap.add_argument("--C", type=int, default=16)
    ap.add_argument("--G", type=int, default=4)
    ap.add_argument("--dilation", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--impls", default="fused,plain", help="implementations to time (fused, plain)")
    ap.add_argument("--k", type=int, default=8, help="adaptive sampling: centre + k of the 8 other supports")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per subprocess")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        try:
            res = child(json.loads(a.child))
        except Exception as exc:  # noqa: BLE001 - reported to the parent
            res = {"error": f"{type(exc).__name__}: {exc}"}
        print(MARK + json.dumps(res), flush=True)
        return 0

    rows = []
    print(f"# kernel_speed: device={a.device} S={a.S} C={a.C} G={a.G} Q=9 (dilation {a.dilation}) "
          f"k={a.k} threads={a.threads or 'default'} repeats={a.repeats} cpus={os.cpu_count()}")
    hdr = (f"{'size':>9} {'kind':>4} {'N':>3} {'impl':>5} {'median s':>9} {'min s':>9} {'cpu s':>9} "
           f"{'warm-up s':>9} {'peak+ MiB':>9}")
    print(hdr)
    for size in a.sizes.split(","):
        W, H = (int(x) for x in size.lower().split("x"))
        N = a.N if W * H < 400_000 else a.n_large
        for kind in a.kinds.split(","):
            res = {}
            for impl in a.impls.split(","):
                cfg = dict(H=H, W=W, S=a.S, N=N, C=a.C, G=a.G, dilation=a.dilation, kind=kind, impl=impl,
                           repeats=a.repeats, threads=a.threads, device=a.device, k=a.k)
                r = run_child(cfg, a.timeout)
                res[impl] = r
                rows.append({**cfg, **r})
                if "error" in r:
                    print(f"{size:>9} {kind:>4} {N:>3} {impl:>5} error: {r['error']}")
                    continue
                mem = r.get("cuda_peak_extra_mib", r["peak_extra_mib"])
                cpu_s = r["cpu_s"] if r.get("cpu_s") is not None else float("nan")
                print(f"{size:>9} {kind:>4} {N:>3} {impl:>5} {r['median_s']:9.3f} {r['min_s']:9.3f} {cpu_s:9.3f} "
                      f"{r['warmup_s']:9.3f} {mem:9.1f}", flush=True)
            if set(res) == {"fused", "plain"} and all("error" not in res[i] for i in res):
                p, f = res["plain"], res["fused"]
                key = "cuda_peak_extra_mib" if "cuda_peak_extra_mib" in p else "peak_extra_mib"
                mem_ratio = p[key] / max(f[key], 0.1)
                cpu_ratio = (p["cpu_s"] or 0) / max(f["cpu_s"] or 1e-9, 1e-9)
                print(f"{size:>9} {kind:>4} ratio plain/fused: time {p['median_s'] / f['median_s']:.1f}x "
                      f"(min {p['min_s'] / f['min_s']:.1f}x, cpu {cpu_ratio:.1f}x), "
                      f"peak memory {mem_ratio:.1f}x ({p[key]:.0f} vs {f[key]:.1f} MiB)", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
