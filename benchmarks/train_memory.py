"""Memory and time of one training step with adaptive supporting-pixel sampling (3 of 8) vs all 8.

Paper Sec. 3.4 reports about half the compute and ~30% less memory with 3 of 8 supports. Each
configuration runs in a fresh subprocess (so peak RSS is its own) on the same synthetic sample:
one warm-up step, then `--repeats` timed steps. Reported per configuration:
- step time (median, seconds) of a full training step (episode forward + backward + Adam);
- bytes saved for backward during the episode (torch saved-tensor hooks, unique storages;
  the autograd history that policy-gradient training has to keep; device independent);
- peak process RSS (CPU) or torch.cuda.max_memory_allocated (CUDA).

usage: .venv/bin/python benchmarks/train_memory.py [--height 96 --width 128 --repeats 3 --threads 1]
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time


def worker(args) -> dict:
    import torch

    from patchflow.pipeline.networks import PatchflowModel
    from patchflow.pipeline.train import SyntheticTrainingData, TrainOptions, make_optimizer, run_episode, step_generator, train_step

    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    torch.manual_seed(0)
    opts = TrainOptions(height=args.height, width=args.width, adaptive_k=args.k,
                        checkpointing=args.checkpointing, iterations=(8, 2, 1))
    data = SyntheticTrainingData(opts, seeds=[0])
    sample = data.sample(0).to(dev)
    model = PatchflowModel().to(dev)
    opt = make_optimizer(model, opts)
    train_step(model, opt, sample, opts, 0)  # warm-up
    # bytes saved for backward (unique storages) during one episode forward
    seen: dict[int, int] = {}

    def pack(t):
        try:
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
        except Exception:  # noqa: BLE001 - e.g. sparse tensors
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        res = run_episode(model, sample, opts, opts.epsilon(1), step_generator(opts, 1, dev))
    saved = sum(seen.values())
    del res
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for i in range(args.repeats):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        train_step(model, opt, sample, opts, 1 + i)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    peak = (torch.cuda.max_memory_allocated() if dev.type == "cuda"
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    return {"k": args.k, "checkpointing": args.checkpointing, "step_s": statistics.median(times),
            "saved_bytes": saved, "peak_bytes": peak, "peak_kind": "cuda_allocated" if dev.type == "cuda" else "rss"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--checkpointing", action=argparse.BooleanOptionalAction, default=False,
                    help="gradient checkpointing in both configurations (default off: the raw history)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--k", type=int, default=8, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    rows = []
    for k in (3, 8):
        cmd = [sys.executable, __file__, "--worker", "--k", str(k), "--height", str(args.height),
               "--width", str(args.width), "--repeats", str(args.repeats), "--threads", str(args.threads),
               "--device", args.device, "--checkpointing" if args.checkpointing else "--no-checkpointing"]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"training step, {args.height}x{args.width} input, 1 ref + 6 sources, iterations 8/2/1, "
          f"device {args.device}, threads {args.threads}, checkpointing {args.checkpointing}")
    print(f"{'supports':>10} {'step s':>8} {'saved for backward MiB':>24} {'peak ' + rows[0]['peak_kind'] + ' MiB':>16}")
    for r in rows:
        print(f"{str(r['k']) + ' of 8':>10} {r['step_s']:8.2f} {r['saved_bytes'] / 2**20:24.1f} {r['peak_bytes'] / 2**20:16.1f}")
    a, b = rows
    print(f"3 of 8 vs all 8: time x{a['step_s'] / b['step_s']:.2f}, saved-for-backward x"
          f"{a['saved_bytes'] / max(b['saved_bytes'], 1):.2f}, peak x{a['peak_bytes'] / max(b['peak_bytes'], 1):.2f}")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
