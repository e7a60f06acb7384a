"""Training throughput and package size of every registered method, in one process.

Quick-preset sizes on ``a2maml.testing.random_batch`` data: 48x48 RGB, 1024
LiDAR points, A = 4 agent slots, batch 32, the small encoders. Each method is
built from its Hydra yaml; every method is warmed up first, then all are timed
step by step in turn over the same batches (full training steps: forward,
losses, backward, Adam) and the median step time is reported, so a machine
shared with other jobs slows every method alike. Prints a Markdown table with frames/s,
the ratio to A2MAML measured in the same run, and the package size (KiB
received by the ego per linked collaborator per frame) of the untrained model
in evaluation mode on the same data.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_methods.py [--steps 10] [--threads 0]

A method may carry Hydra overrides after a colon, to time an option against the default in the
same run, e.g. ``--methods a2maml a2maml:method.hazard_map_weight=1.0``; the ratio column is then
to the first entry. The batches carry ``random_batch``'s LiDAR hazard flags, which only the
hazard map loss reads.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from a2maml.methods import METHODS
from a2maml.testing import random_batch
from trainers.experiment import build_model, compose
from trainers.trainer import clean_sensor_copy
from a2maml import contract as C

BATCH, AGENTS, HEIGHT, WIDTH, POINTS = 32, 4, 48, 48, 1024


def build(entry: str):
    """A method of the registry, optionally ``name:override,override`` (Hydra overrides)."""
    name, _, extra = entry.partition(":")
    return build_model(compose([f"method={name}", "encoder=small", "preset=quick", *filter(None, extra.split(","))]),
                       AGENTS)



class TrainStep:
    """One full training step of a method (forward, losses, backward, Adam)."""

    def __init__(self, model):
        self.model = model
        self.optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

    def __call__(self, td) -> None:
        self.model.train()
        td = td.clone()
        if getattr(self.model, "needs_clean_inputs", False):  # feature_nll: the trainer's clean copy
            td.set(C.CLEAN, clean_sensor_copy(td))
        out = self.model(td)
        loss = sum(self.model.losses(out).values())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()


def seconds(step: TrainStep, td) -> float:
    start = time.perf_counter()
    step(td)
    return time.perf_counter() - start


@torch.no_grad()
def package_kib_per_link(model, batches) -> float:
    model.eval()
    sent, links = 0.0, 0.0
    for td in batches:
        out = model(td.clone())
        sent += float(model.package_bytes(out).sum())
        links += float(model.links(out).sum())
    return sent / max(links, 1.0) / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="timed training steps per method and round")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="passes over the timed batches")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    parser.add_argument("--methods", nargs="*", default=None, help="subset of the registry (default: all)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.methods or ["a2maml", *sorted(set(METHODS) - {"a2maml"})]
    batches = [random_batch(BATCH, AGENTS, HEIGHT, WIDTH, POINTS, seed=i) for i in range(args.warmup + args.steps)]
    models, package_kib = {}, {}
    for name in names:
        torch.manual_seed(0)
        models[name] = build(name)
        package_kib[name] = package_kib_per_link(models[name], batches[:4])  # before any training step
    steps = {name: TrainStep(model) for name, model in models.items()}
    for name in names:  # warm-up of every method before any timing (allocator, thread pool)
        for td in batches[:args.warmup]:
            steps[name](td)
    times = {name: [] for name in names}
    load_before = os.getloadavg()[0]
    for _ in range(args.repeats):  # interleaved step by step, so a busy machine slows every method alike
        for td in batches[args.warmup:]:
            for name in names:
                times[name].append(seconds(steps[name], td))
    load_after = os.getloadavg()[0]
    rows = {name: (sum(p.numel() for p in models[name].parameters()), BATCH / statistics.median(times[name]),
                   package_kib[name]) for name in names}
    reference = rows.get("a2maml", rows[names[0]])[1]
    print(f"\nTraining throughput, random_batch {BATCH} x {AGENTS} agents, {HEIGHT}x{WIDTH} RGB, {POINTS} points; "
          f"median step time over {args.repeats} x {args.steps} steps interleaved across methods, after "
          f"{args.warmup} warm-up steps; load average {load_before:.1f} -> {load_after:.1f}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}\n")
    print(f"| method | parameters | train frames/s | vs {'a2maml' if 'a2maml' in rows else names[0]} | package KiB/link (untrained, eval) |")
    print("|---|---:|---:|---:|---:|")
    for name, (params, fps, kib) in rows.items():
        print(f"| {name} | {params:,} | {fps:.1f} | {fps / reference:.2f}x | {kib:.3f} |")


if __name__ == "__main__":
    main()
