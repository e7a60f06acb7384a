"""Frames per second of the built-in simulator on one CPU thread.

Usage: OMP_NUM_THREADS=1 python benchmarks/bench_sim.py [--frames 400] [--runs 5]

Measures (1) the raw ``Simulator.step`` (sensors for ego + 3 collaborators,
48x48 camera, 16x64 LiDAR, default background, expert label), median over
runs, per scenario; (2) the same through TorchRL's ``GymWrapper(...).rollout``
with a policy that copies the expert's brake decision. Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from a2maml.sim import SimConfig, make_sim  # noqa: E402
from a2maml.sim.env import ENV_IDS  # noqa: E402


def bench_raw(name: str, cfg: SimConfig, frames: int, runs: int) -> tuple[float, float]:
    """(median fps of step() only, median fps including resets)."""
    sim = make_sim(name, cfg)
    sim.reset(0)  # warm-up: ground texture cache, numpy code paths
    step_fps, all_fps = [], []
    for r in range(runs):
        seed = 1000 * (r + 1)
        obs, info = sim.reset(seed)
        t_step, n, t0 = 0.0, 0, time.perf_counter()
        while n < frames:
            a = info["expert_brake"]
            t = time.perf_counter()
            obs, _, term, trunc, info = sim.step(a)
            t_step += time.perf_counter() - t
            n += 1
            if term or trunc:
                seed += 1
                obs, info = sim.reset(seed)
        all_fps.append(n / (time.perf_counter() - t0))
        step_fps.append(n / t_step)
    return float(np.median(step_fps)), float(np.median(all_fps))


def bench_torchrl(env_id: str, cfg: SimConfig, frames: int, runs: int) -> float:
    import gymnasium as gym
    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.envs import GymWrapper

    from a2maml.sim import register_envs

    torch.set_num_threads(1)
    register_envs()
    base = gym.make(env_id, config=cfg)
    env = GymWrapper(base)
    sim = base.unwrapped.sim

    def expert(_obs_valid):  # reads the label from the simulator: the wrapper cost is what we time
        return torch.nn.functional.one_hot(torch.tensor(sim.expert_brake()), 2)

    policy = TensorDictModule(expert, in_keys=[("agents", "valid")], out_keys=["action"])
    env.set_seed(0)
    env.rollout(5, policy)
    fps = []
    for _ in range(runs):
        t0 = time.perf_counter()
        n = 0
        while n < frames:
            td = env.rollout(frames - n, policy, break_when_any_done=True)
            n += td.shape[0]
        fps.append(n / (time.perf_counter() - t0))
    return float(np.median(fps))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--no-torchrl", action="store_true")
    args = ap.parse_args()
    cfg = SimConfig(min_collaborators=3, max_collaborators=3)  # 4 agents: the worst case
    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, {args.runs} runs x {args.frames} frames, "
          f"camera {cfg.camera.height}x{cfg.camera.width}, LiDAR {cfg.lidar.channels}x{cfg.lidar.azimuth_steps}, "
          f"4 agents, {cfg.num_background} background\n")
    print("| scenario | step fps (median) | fps incl. resets | TorchRL rollout fps | raw / TorchRL |")
    print("|---|---|---|---|---|")
    ids = {v: k for k, v in ENV_IDS.items()}
    for name in ("overtaking", "left_turn", "red_light"):
        step_fps, all_fps = bench_raw(name, cfg, args.frames, args.runs)
        if args.no_torchrl:
            print(f"| {name} | {step_fps:.0f} | {all_fps:.0f} | - | - |")
            continue
        trl = bench_torchrl(ids[name], cfg, args.frames, args.runs)
        print(f"| {name} | {step_fps:.0f} | {all_fps:.0f} | {trl:.0f} | {step_fps / trl:.2f} |")


if __name__ == "__main__":
    main()
