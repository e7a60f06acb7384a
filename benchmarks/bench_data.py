"""Dataset pipeline speed: generation through TorchRL into memmap, and random-batch loading.

    OMP_NUM_THREADS=1 python benchmarks/bench_data.py [--trails 8] [--runs 3]

Generation is timed end to end (simulator + GymWrapper rollout + memmap write)
on one thread, so frames/s is per core. Loading draws random batches of 32
from the memmap split (sorted indices, as the trainer does), and corrupts them
(the trainer's per-batch cost), each timed separately.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.generate import generate_dataset
from a2maml.data.storage import open_dataset
from a2maml.sim import SimConfig


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--trails", type=int, default=8)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for scenario in ("overtaking", "left_turn", "red_light"):
        fps = []
        for run in range(args.runs):
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "ds"
                start = time.perf_counter()
                generate_dataset(path, scenario, SimConfig(), {"train": args.trails, "test": 1}, seed=run, progress=False)
                fps.append((args.trails + 1) * SimConfig().episode_length / (time.perf_counter() - start))
                if scenario == "overtaking" and run == 0:
                    td = open_dataset(path)["train"]
                    load, corrupt = [], []
                    corr = SensorCorruption(CorruptionConfig(p=0.3))
                    for _ in range(5):
                        start = time.perf_counter()
                        batches = [td[torch.randint(0, td.batch_size[0], (32,)).sort().values] for _ in range(50)]
                        load.append(50 * 32 / (time.perf_counter() - start))
                        start = time.perf_counter()
                        for b in batches:
                            corr(b, stream=1)
                        corrupt.append(50 * 32 / (time.perf_counter() - start))
        rows.append((scenario, statistics.median(fps)))
    print("| scenario | generation frames/s (1 thread, sim + TorchRL + memmap) |")
    print("|---|---|")
    for name, f in rows:
        print(f"| {name} | {f:.0f} |")
    print(f"\nloading random batches of 32 from memmap: {statistics.median(load):.0f} frames/s (median of 5)")
    print(f"corrupting batches of 32 (p = 0.3): {statistics.median(corrupt):.0f} frames/s (median of 5)")


if __name__ == "__main__":
    main()
