"""Training throughput: one supervised pre-training step (`pipeline/pretrain.py`) against one
REINFORCE step (`pipeline/train.py`) on the same 288x384 synthetic sample, same machine, same
threads, interleaved so that machine load affects both alike.

The pre-training step runs twice: as `patchflow train` does by default (the sources' features
a stop-gradient target) and with `--pretrain-source-gradients`.
Prints seconds per step (median of --repeats after one warm-up each), samples/s and the ratio.
Usage: .venv/bin/python benchmarks/pretrain_speed.py [--height 288 --width 384] [--sources 6]
       [--pretrain-sources 4] [--repeats 3] [--threads 1] [--device cpu]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchflow.pipeline.networks import PatchflowModel  # noqa: E402
from patchflow.pipeline.pretrain import PretrainOptions, from_train_sample, pretrain_step  # noqa: E402
from patchflow.pipeline.train import SyntheticTrainingData, TrainOptions, make_optimizer, train_step  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=288)
    ap.add_argument("--width", type=int, default=384)
    ap.add_argument("--sources", type=int, default=6, help="sources of the REINFORCE sample (paper 6)")
    ap.add_argument("--pretrain-sources", type=int, default=4, help="sources of the pre-training sample")
    ap.add_argument("--pixels", type=int, default=512, help="pre-training pixels per scale")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    o = TrainOptions(height=args.height, width=args.width, num_sources=args.sources)
    smp = SyntheticTrainingData(o, [0]).sample(0)
    ps = from_train_sample(smp)
    k = args.pretrain_sources + 1
    ps_small = from_train_sample(type(smp)(smp.images[:k], smp.K[:k], smp.cam_T_world[:k], smp.depth, smp.normal,
                                           smp.depth_range)).to(dev)
    smp = smp.to(dev)
    m_rl, m_pt = PatchflowModel().to(dev), PatchflowModel().to(dev)
    opt_rl, opt_pt = make_optimizer(m_rl, o), make_optimizer(m_pt, o)
    po = PretrainOptions(pixels_per_scale=args.pixels)
    po_src = po.model_copy(update={"source_gradients": True})
    m_src = PatchflowModel().to(dev)
    opt_src = make_optimizer(m_src, o)
    t_rl, t_pt, t_src = [], [], []

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    for i in range(args.repeats + 1):
        sync()
        t0 = time.perf_counter()
        train_step(m_rl, opt_rl, smp, o, i)
        sync()
        t1 = time.perf_counter()
        pretrain_step(m_pt, opt_pt, ps_small, po, i)
        sync()
        t2 = time.perf_counter()
        pretrain_step(m_src, opt_src, ps_small, po_src, i)
        sync()
        t3 = time.perf_counter()
        if i > 0:
            t_rl.append(t1 - t0)
            t_pt.append(t2 - t1)
            t_src.append(t3 - t2)
    rl, pt, ps_ = float(np.median(t_rl)), float(np.median(t_pt)), float(np.median(t_src))
    print(f"{args.height}x{args.width}, {args.threads} thread(s), device {args.device}")
    print(f"REINFORCE step (1 ref + {args.sources} sources, iterations {o.iterations}): {rl:.2f} s/step "
          f"({1 / rl:.3f} samples/s)  runs: {', '.join(f'{x:.2f}' for x in t_rl)}")
    print(f"pre-training step (1 ref + {args.pretrain_sources} sources, {args.pixels} px/scale): {pt:.2f} s/step "
          f"({1 / pt:.3f} samples/s)  runs: {', '.join(f'{x:.2f}' for x in t_pt)}")
    print(f"  the same with gradients through the sources (--pretrain-source-gradients): {ps_:.2f} s/step "
          f"({1 / ps_:.3f} samples/s)  runs: {', '.join(f'{x:.2f}' for x in t_src)}")
    print(f"speed-up: {rl / pt:.1f}x (with source gradients {rl / ps_:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
