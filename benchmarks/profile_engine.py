"""Where the engine's time goes: one view of benchmarks/engine_speed.py (hololens_000_dev
00084.png at 540x360, 4 sources, every stage) sampled by py-spy (Python frames; --native adds the
C++ kernels' and torch's own frames, at a large cost in speed), summarised per function of
patchflow.pipeline.

Prints the per-stage wall times of the run, and the functions of pipeline/ with their
inclusive share (time spent in them and everything they call), plus the leaf frames outside
patchflow (torch ops, the C++ kernel) with their self share. py-spy is not a dependency of the
project: `pip install py-spy` into the venv first. --steps times each stage and each engine step
(photometric scoring, geometric errors, candidates, view selection, ...) with timers instead,
which needs no py-spy.

Usage: .venv/bin/python benchmarks/profile_engine.py [--scorer ncc|learned] [--repeats 3]
       [--rate 200] [--native] [--steps] [--set key=json ...] [--json FILE]
"""
from __future__ import annotations

import argparse
import collections
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _frames(stack: str) -> list[str]:
    return stack.split(";")


def summarise(raw: Path, top: int = 25) -> dict:
    """Shares of the samples taken inside `view_timing.time_view` (the timed region): inclusive per
    function of patchflow (a function counted once per sample however deep it recurses) and
    self per leaf frame (where the CPU was)."""
    incl = collections.Counter()
    leaf = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = _frames(stack)
        if not any(f.startswith("time_view (") and "view_timing" in f for f in frames):
            continue
        n = int(count)
        total += n
        seen = set()
        for f in frames:
            if "patchflow" in f or "pipeline/" in f:
                name = f.split(" (")[0]
                if name not in seen:
                    seen.add(name)
                    incl[name] += n
        leaf[frames[-1].split(" (")[0]] += n
    return {
        "samples": total,
        "inclusive": [(k, v / max(total, 1)) for k, v in incl.most_common(top)],
        "leaves": [(k, v / max(total, 1)) for k, v in leaf.most_common(top)],
    }


#: the engine steps timed per stage by --steps (names in pipeline.patchmatch's namespace, where
#: run_stage and patchmatch_iteration look them up)
STEPS = ("photometric_scores", "geometric_errors", "propose_candidates", "select_views", "joint_view_selection",
         "build_context", "upsample_planes", "init_planes", "choose_candidates", "prior_penalty")


def step_breakdown(cfg: dict) -> tuple[dict, dict]:
    """Wall seconds per (stage, engine step) of one view, averaged over cfg['repeats'] runs, by
    wrapping STEPS and run_stage with timers in this process (the timing result of
    engine_speed's child, the per-stage table)."""
    import collections
    import functools
    import time

    sys.path.insert(0, str(REPO / "benchmarks"))
    sys.path.insert(0, str(REPO))
    import engine_speed

    import patchflow.pipeline.patchmatch as pm

    acc: dict = collections.defaultdict(float)
    current = {"stage": None}

    def timed(name, f):
        @functools.wraps(f)
        def g(*a, **k):
            t = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[(current["stage"], name)] += time.perf_counter() - t
        return g

    saved = {n: getattr(pm, n) for n in (*STEPS, "run_stage") if hasattr(pm, n)}
    for n in STEPS:
        if n in saved:
            setattr(pm, n, timed(n, saved[n]))

    def run_stage(options, problem, model=None, generator=None):
        current["stage"] = problem.stage
        t = time.perf_counter()
        try:
            return saved["run_stage"](options, problem, model, generator)
        finally:
            acc[(problem.stage, "stage total")] += time.perf_counter() - t

    pm.run_stage = run_stage
    try:
        timing = engine_speed._child(cfg)
    finally:
        for n, f in saved.items():
            setattr(pm, n, f)
    runs = max(1, int(cfg.get("repeats", 1)))
    table: dict = {}
    for (stage, name), sec in acc.items():
        table.setdefault(f"stage {stage}", {})[name] = sec / runs
    return timing, table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scorer", default="ncc")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="PatchMatchOptions override key=json")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--steps", action="store_true",
                    help="instead of sampling: wall time per stage and engine step (timers, no py-spy)")
    ap.add_argument("--native", action="store_true",
                    help="also sample native frames (C++ kernels, torch ops); slows the run ~5x, so "
                    "shares shift towards the sampled native code")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    overrides = {kv.split("=", 1)[0]: json.loads(kv.split("=", 1)[1]) for kv in args.set}
    cfg = dict(scene="hololens", scorer=args.scorer, gc=True, k=8, kernel="auto", threads=args.threads,
               repeats=args.repeats, overrides=overrides)
    if args.steps:
        timing, table = step_breakdown(cfg)
        print(f"{args.scorer}: best of {args.repeats} {timing['seconds_per_view']:.2f} s/view; per stage, mean "
              f"wall seconds of each engine step (timers around them; the rest is run_stage's own glue):")
        for stage, row in sorted(table.items()):
            total = row.pop("stage total", 0.0)
            print(f"  {stage}: {total:.3f} s  " + "  ".join(f"{n} {v:.3f}" for n, v in
                                                          sorted(row.items(), key=lambda x: -x[1])))
        if args.json:
            Path(args.json).write_text(json.dumps({"config": cfg, "timing": timing, "steps": table}, indent=1))
        return 0
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(spy).exists():
        print("py-spy not found: pip install py-spy into this venv", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "stacks.txt"
        cmd = [spy, "record", *(["--native"] if args.native else []), "--format", "raw", "--rate", str(args.rate), "--output", str(raw),
               "--", sys.executable, str(REPO / "benchmarks" / "engine_speed.py"), "--child", json.dumps(cfg)]
        p = subprocess.run(cmd, capture_output=True, text=True)
        result = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        if p.returncode != 0 or not result:
            print(p.stderr[-2000:], file=sys.stderr)
            return 1
        timing = json.loads(result[-1][7:])
        summary = summarise(raw, args.top)
    print(f"{args.scorer}: best of {args.repeats} {timing['seconds_per_view']:.2f} s/view, stages "
          + " / ".join(f"{s:.2f}" for s in timing["stage_seconds"]) + f" s; {summary['samples']} samples "
          f"(all {args.repeats} runs, py-spy{' --native' if args.native else ''} at {args.rate} Hz)")
    print("\ninclusive share, pipeline functions:")
    for name, share in summary["inclusive"]:
        print(f"  {100 * share:5.1f} %  {name}")
    print("\nself share, leaf frames:")
    for name, share in summary["leaves"]:
        print(f"  {100 * share:5.1f} %  {name}")
    if args.json:
        Path(args.json).write_text(json.dumps({"config": cfg, "timing": timing, **summary}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
