"""Per-view wall time and peak memory of the PatchMatch engine (all stages of one reference view).

Scenes: hololens_000_dev at 540x360 (reference 00084.png, sources 3 previous + next) and
dtu_scan24 at 1600x1200 (reference view 24, the 4 views sharing most sparse points), 4 sources.
Configurations: scorer ncc / learned, geometric consistency on / off, adaptive_sampling_k 3/5/8,
fused kernel auto / off. Each configuration runs in a fresh subprocess so its peak RSS
(ru_maxrss) is its own. With geometric consistency every stage > 0 uses the reference's own
previous-stage maps as the sources' maps (same shapes and cost as real source maps).
"cpu s" is the process CPU time of the timed region (less sensitive to a shared, loaded machine
than wall time). --repeats R times the view R times in the same process (features included)
and reports the fastest run ("s/view", its "cpu s" and stages) and the median wall time
("med s"); the learned weights are loaded before the timed region. Anchor: PatchmatchNet 0.97 s/view and 608 MiB peak RSS at 540x360 with 4 sources on this CPU.

Scorer `patchmatchnet`: the peer itself (benchmarks/patchmatchnet_peer.py, code and weights
imported from ../shared/peers/PatchmatchNet) on the same view, sources and depth range; with it
the run ends with each configuration's time and memory as multiples of the peer's. --rounds R
alternates all configurations R times (a drifting machine load hits all of them alike).

Usage: .venv/bin/python benchmarks/engine_speed.py [--scenes hololens,dtu] [--scorers ncc,learned,patchmatchnet]
       [--k 3,5,8] [--gc on,off] [--kernel auto,off] [--threads N] [--repeats R] [--rounds R]
       [--preset NAME] [--set key=json ...] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data"))
ANCHOR = {"seconds_per_view": 0.97, "peak_rss_mib": 608}
#: scorer name of the peer configuration: PatchmatchNet itself, timed in the same run
PEER = "patchmatchnet"


def _child(cfg: dict) -> dict:
    """Run one configuration in this process; returns timing and memory figures."""
    import cv2
    import torch

    sys.path.insert(0, str(REPO / "benchmarks"))
    sys.path.insert(0, str(REPO))
    from depth_quality import best_sources, depth_range, read_colmap
    from view_timing import time_view

    from patchflow.pipeline.options import PatchMatchOptions

    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    scene = DATA / ("hololens_000_dev" if cfg["scene"] == "hololens" else "dtu_scan24")
    names, K, T, sparse, size, ids = read_colmap(scene, with_ids=True)
    if cfg["scene"] == "hololens":
        index = {n: i for i, n in enumerate(names)}
        ref = index["00084.png"]
        srcs = [index[f"{84 + d:05d}.png"] for d in (-1, -2, -3, 1)]
    else:
        ref = 24
        srcs = best_sources(ids, ref, 4)
    imgs = {v: cv2.cvtColor(cv2.imread(str(scene / "images" / names[v])), cv2.COLOR_BGR2RGB) for v in [ref, *srcs]}
    if cfg["scorer"] == PEER:
        return _child_peer(cfg, imgs, K, T, sparse, ref, srcs)
    opts = PatchMatchOptions(
        scorer=cfg["scorer"], geometric_consistency=cfg["gc"], adaptive_sampling_k=cfg["k"],
        fused_kernel=cfg["kernel"], **cfg.get("overrides", {}),
    )
    model = None
    if opts.fused_kernel != "off":  # build / load the fused kernel outside the timed region
        from patchflow.pipeline.kernels import unavailable_reason

        unavailable_reason("cpu")
    if opts.scorer == "learned":  # the weights are read before the timed region
        from patchflow.pipeline.networks import load_pretrained

        model = load_pretrained("cpu")
    dr = depth_range(sparse[ref])
    runs = [time_view(opts, model, imgs, K, T, dr, ref, srcs) for _ in range(max(1, int(cfg.get("repeats", 1))))]
    return _summary(runs, imgs[ref])


def _summary(runs: list[dict], ref_image) -> dict:
    """The fastest run with the median, this process's peak RSS, the view size and threads."""
    import torch
    from view_timing import best_of

    return {**best_of(runs), "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "size": list(ref_image.shape[:2]), "threads": torch.get_num_threads()}


def _child_peer(cfg: dict, imgs, K, T, sparse, ref, srcs) -> dict:
    """PatchmatchNet (benchmarks/patchmatchnet_peer.py) on the same view, sources and depth
    range; timed like ours (network built and weights read before the timed region)."""
    import patchmatchnet_peer as peer
    from depth_quality import depth_range

    net = peer.load()
    views = [ref, *srcs]
    dr = depth_range(sparse[ref])
    runs = []
    for _ in range(max(1, int(cfg.get("repeats", 1)))):
        c0 = time.process_time()
        t0 = time.perf_counter()
        peer.depth(net, [imgs[v] for v in views], [K[v] for v in views], [T[v] for v in views], dr)
        runs.append({"seconds_per_view": time.perf_counter() - t0, "cpu_seconds_per_view": time.process_time() - c0,
                     "feature_seconds": 0.0, "stage_seconds": []})
    return _summary(runs, imgs[ref])


def _run_child(cfg: dict) -> dict:
    """One configuration in a fresh subprocess (its peak RSS is its own)."""
    p = subprocess.run([sys.executable, __file__, "--child", json.dumps(cfg)], capture_output=True, text=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not line:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(line[-1][7:])


def _print_ratios(rows: list[dict]) -> None:
    """Per scene: each configuration's best s/view and peak memory over PatchmatchNet's."""
    for scene in dict.fromkeys(r["scene"] for r in rows):
        peer = [r for r in rows if r["scene"] == scene and r["scorer"] == PEER]
        if not peer:
            continue
        t0 = min(r["seconds_per_view"] for r in peer)
        m0 = min(r["peak_rss_mib"] for r in peer)
        seen = {}
        for r in rows:
            if r["scene"] != scene or r["scorer"] == PEER:
                continue
            key = (r["scorer"], r["gc"], r["k"], r["kernel"], json.dumps(r["overrides"], sort_keys=True))
            best = seen.get(key)
            if best is None or r["seconds_per_view"] < best["seconds_per_view"]:
                seen[key] = r
        for (scorer, gc, k, kernel, ov), r in seen.items():
            print(f"{scene}: {scorer} gc={'on' if gc else 'off'} k={k} {kernel} {ov if ov != '{}' else ''}: "
                  f"{r['seconds_per_view'] / t0:.2f}x PatchmatchNet's time ({t0:.2f} s), "
                  f"{r['peak_rss_mib'] / m0:.2f}x its peak memory ({m0:.0f} MiB)", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="hololens,dtu")
    ap.add_argument("--scorers", default="ncc,learned")
    ap.add_argument("--k", default="8,5,3")
    ap.add_argument("--gc", default="on,off")
    ap.add_argument("--kernel", default="auto")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="timed runs per configuration (fastest reported)")
    ap.add_argument("--set", action="append", default=[], help="PatchMatchOptions override key=json")
    ap.add_argument("--preset", default="", help="engine fields of this job-spec preset (e.g. fast) as overrides "
                    "(scorer, gc and k stay the --scorers / --gc / --k given)")
    ap.add_argument("--rounds", type=int, default=1, help="run every configuration this many times, alternating")
    ap.add_argument("--json", default="", help="write every row to this JSON file")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(_child(json.loads(args.child))), flush=True)
        return 0
    overrides = {}
    if args.preset:  # the preset's engine fields, then --set on top
        sys.path.insert(0, str(REPO))
        from patchflow.service.job.spec import PRESETS

        overrides.update({k: v for k, v in (PRESETS[args.preset].fields().get("patchmatch") or {}).items()
                          if k not in ("scorer", "geometric_consistency", "adaptive_sampling_k", "fused_kernel")})
    for kv in args.set:
        k, v = kv.split("=", 1)
        overrides[k] = json.loads(v)
    cfgs = []
    for scene in args.scenes.split(","):
        for scorer in args.scorers.split(","):
            for gc in args.gc.split(","):
                for k in [int(x) for x in args.k.split(",")]:
                    for kernel in args.kernel.split(","):
                        cfg = dict(scene=scene, scorer=scorer, gc=gc == "on", k=k, kernel=kernel,
                                   threads=args.threads, repeats=args.repeats, overrides=overrides)
                        if scorer == PEER:  # its settings are its own: one row per scene
                            cfg.update(gc=False, k=0, kernel="-", overrides={})
                        if cfg not in cfgs:
                            cfgs.append(cfg)
    rows = []
    print(f"{'scene':<9} {'scorer':<13} {'gc':<4} {'k':>2} {'kernel':<6} {'s/view':>8} {'med s':>7} {'cpu s':>7} "
          f"{'feat s':>6} {'peak MiB':>9} stages [s]", flush=True)
    for _ in range(max(1, args.rounds)):  # rounds alternate the configurations (load drifts)
        for cfg in cfgs:
            r = _run_child(cfg)
            gc = "on" if cfg["gc"] else "off"
            head = f"{cfg['scene']:<9} {cfg['scorer']:<13} {gc:<4} {cfg['k']:>2} {cfg['kernel']:<6}"
            if "error" in r:
                print(f"{head} failed: {r['error']}", flush=True)
                continue
            rows.append({**cfg, **r})
            print(f"{head} {r['seconds_per_view']:8.2f} {r['median_seconds_per_view']:7.2f} "
                  f"{r['cpu_seconds_per_view']:7.2f} {r['feature_seconds']:6.2f} {r['peak_rss_mib']:9.0f} "
                  + " ".join(f"{x:.2f}" for x in r["stage_seconds"]), flush=True)
    _print_ratios(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print(f"anchor: PatchmatchNet {ANCHOR['seconds_per_view']} s/view, {ANCHOR['peak_rss_mib']} MiB at 540x360, 4 sources")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
