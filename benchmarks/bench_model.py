"""Model speed for the quick and paper presets: training throughput, decision latency, FLOP/s ratio.

    python benchmarks/bench_model.py [--presets quick paper] [--threads 2]

* training throughput: frames/s of forward + backward + Adam on random contract
  batches of 32 (4 agents) at the preset's sensor sizes, a random 30 % of the sources flagged
  as corrupted (corruption.p = 0.3: what feature_nll's clean pass encodes);
* latency: one ego decision (batch 1, 4 agents), eval mode, median over runs, of the model as
  `trainers.drive` decides with it (BatchNorm folded into the convolutions,
  a2maml.models.inference; under torch.inference_mode) and, in the last column, of the
  eval-mode model as trained;
* FLOP/s ratio: the model's achieved FLOP/s (FLOPs counted by
  torch.utils.flop_counter over one training step) divided by a plain
  float32 matmul's FLOP/s measured in the same process.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package, not an installed one
from a2maml.testing import random_batch  # noqa: E402
from trainers.experiment import build_model, compose  # noqa: E402  (the one config -> model assembly)
from trainers.trainer import clean_sensor_copy  # noqa: E402
from a2maml import contract as C  # noqa: E402
from a2maml.models.inference import fold_batch_norm  # noqa: E402
from a2maml.runtime import ALLOCATORS, configure_allocator  # noqa: E402
from a2maml.evaluation import autocast  # noqa: E402

CORRUPTION_P = 0.3  # the quick preset's training corruption rate (corruption.p)
SIZES = {"quick": dict(height=48, width=48, points=1024), "paper": dict(height=224, width=224, points=2048)}


def matmul_flops(n=1024, reps=10):
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - start)


def bench(preset, steps, method="a2maml", overrides=()):
    cfg = compose([f"preset={preset}", f"method={method}", *overrides])
    model = build_model(cfg, 4)
    amp = bool(cfg.trainer.amp)  # a variant "trainer.amp=true": the training step under bf16 autocast, as the trainer runs it
    size = SIZES[preset]
    batch = random_batch(32, 4, size["height"], size["width"], size["points"], seed=0)
    if getattr(model, "needs_clean_inputs", False):  # feature_nll: the trainer's clean copy
        batch.set(C.CLEAN, clean_sensor_copy(batch))
    # the corruption stage's flags at the training rate (the sensors themselves stay as drawn): which
    # sources feature_nll's clean pass encodes (method.clean_pass_sources=needed) depends on them
    g = torch.Generator().manual_seed(5)
    for m in C.MODALITIES:
        batch.set(C.corrupted_key(m), torch.rand(batch.get(C.VALID).shape, generator=g) < CORRUPTION_P)
    opt = torch.optim.Adam(model.parameters(), 1e-3)

    def step():
        with autocast(torch.device("cpu"), amp):
            out = model(batch.clone())
            loss = sum(model.losses(out).values())
        opt.zero_grad()
        loss.backward()
        opt.step()

    model.train()
    step()
    with FlopCounterMode(display=False) as counter:
        step()
    flops = counter.get_total_flops()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    t_step = statistics.median(times)
    model.eval()
    decider = fold_batch_norm(model)  # what trainers.drive decides with (BatchNorm folded)
    one = random_batch(1, 4, size["height"], size["width"], size["points"], seed=1)
    lat = {"folded": [], "eager": []}
    with torch.inference_mode():  # as trainers.drive decides
        for _ in range(3):
            model(one.clone()), decider(one.clone())
        for _ in range(30):  # interleaved, so load changes hit both alike
            for name, m in (("folded", decider), ("eager", model)):
                start = time.perf_counter()
                m(one.clone())
                lat[name].append(time.perf_counter() - start)
    return (32 / t_step, statistics.median(lat["folded"]) * 1000, flops / t_step,
            statistics.median(lat["eager"]) * 1000)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--presets", nargs="+", default=["quick", "paper"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--variant", action="append", default=[],
                        help="also time the quick preset with these space-separated Hydra overrides "
                             "(interleaved with the default, for same-run ratios); repeatable")
    parser.add_argument("--rounds", type=int, default=1, help="passes over default + variants (median reported)")
    parser.add_argument("--allocator", choices=ALLOCATORS, default="reuse",
                        help="trainer.allocator for this process (a2maml/runtime.py; the trainer's default: reuse)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tuned = configure_allocator(args.allocator)
    peak = matmul_flops()
    print(f"torch {torch.__version__}, {args.threads} threads, allocator {args.allocator} "
          f"({'set' if tuned else 'glibc defaults'}), matmul reference {peak / 1e9:.1f} GFLOP/s\n")
    print("| preset | train frames/s | latency per decision (ms, batch 1, 4 agents) | model GFLOP/s | ratio to matmul "
          "| latency, BatchNorm not folded (ms) |")
    print("|---|---|---|---|---|---|")
    for preset in args.presets:
        fps, lat, flops, eager = bench(preset, args.steps if preset == "quick" else max(2, args.steps // 5))
        print(f"| {preset} | {fps:.0f} | {lat:.2f} | {flops / 1e9:.2f} | {flops / peak:.3f} | {eager:.2f} |")
    if args.variant:
        variants = [("default", [])] + [(v, v.split()) for v in args.variant]
        runs = {name: [] for name, _ in variants}
        for _ in range(args.rounds):  # interleaved, so load changes hit every variant alike
            for name, over in variants:
                runs[name].append(bench("quick", args.steps, overrides=over)[:2])
        print("\n| quick variant | train frames/s (median) | latency ms (median) | fps vs default | latency vs default |")
        print("|---|---|---|---|---|")
        base_fps = statistics.median(r[0] for r in runs["default"])
        base_lat = statistics.median(r[1] for r in runs["default"])
        for name, _ in variants:
            fps = statistics.median(r[0] for r in runs[name])
            lat = statistics.median(r[1] for r in runs[name])
            print(f"| {name} | {fps:.0f} | {lat:.2f} | {fps / base_fps:.2f}x | {lat / base_lat:.2f}x |")


if __name__ == "__main__":
    main()
