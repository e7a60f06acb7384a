"""Cost per frame of each fault family (a2maml/modalities/faults.py) beside the paper's five types.

    OMP_NUM_THREADS=1 python benchmarks/bench_faults.py [--frames 64] [--agents 4] [--runs 3] [--device cpu]

A batch of ``frames`` random frames at the quick preset's sensor sizes (48 x 48 camera, 16 x 64
LiDAR returns, ``agents`` slots, every sensor present) is corrupted at p = 1 with one type or
family alone (severities 1-5 drawn per instance), ``runs`` times; the median time per frame is
printed for each, and its ratio to the mean of the paper's five types measured in the same run.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from a2maml import contract as C
from a2maml.data.corruption import CORRUPTION_TYPES, CorruptionConfig, SensorCorruption
from a2maml.testing import random_batch


def batch(frames: int, agents: int) -> "torch.Tensor":
    td = random_batch(frames, agents, 48, 48, 16 * 64, seed=0, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    for m in C.MODALITIES:
        td[C.available_key(m)][:] = True
    return td


def time_type(td, modality: str, name: str, runs: int, device: torch.device) -> float:
    """Median seconds per frame of corrupting ``td`` with ``name`` alone at p = 1."""
    cfg = CorruptionConfig(p=1.0, rgb_types=[name] if modality == "rgb" else [],
                           lidar_types=[name] if modality == "lidar" else [])
    stage = SensorCorruption(cfg)
    td = td.to(device)
    stage(td.clone())  # warm-up: the noise bank, kernels
    times = []
    for _ in range(runs):
        x = td.clone()
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        stage(x)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return statistics.median(times) / td.batch_size[0]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    td = batch(args.frames, args.agents)
    print(f"# {platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s), torch "
          f"{torch.__version__}, device {device}, {args.frames} frames x {args.agents} agents")
    costs = {(m, t): time_type(td, m, t, args.runs, device) for m in C.MODALITIES for t in CORRUPTION_TYPES[m]}
    paper = statistics.mean(v for (m, t), v in costs.items() if CORRUPTION_TYPES[m].index(t) < 3 and
                            (m == "rgb" or CORRUPTION_TYPES[m].index(t) < 2))
    print("| modality | type or family | ms per frame | x the paper's types' mean |")
    print("|---|---|---:|---:|")
    for (m, t), v in costs.items():
        print(f"| {m} | {t} | {v * 1e3:.3f} | {v / paper:.1f} |")


if __name__ == "__main__":
    main()
