"""Frames per second of the built-in simulator on one CPU thread.

Usage: OMP_NUM_THREADS=1 python benchmarks/bench_sim.py [--frames 400] [--runs 5] [--backend numba|numpy]
       OMP_NUM_THREADS=1 python benchmarks/bench_sim.py --compare [--trails 8] [--rounds 5] [--golden 6]

Default mode: (1) the raw ``Simulator.step`` (sensors for ego + 3 collaborators, 48x48 camera,
16x64 LiDAR, default background, expert label), median over runs, per scenario; (2) the same
through TorchRL's ``GymWrapper(...).rollout`` with a policy that copies the expert. Prints a
Markdown table.

``--compare``: the numpy reference against the compiled (numba) backend in one process, per
scenario: trail-frames per second over the same expert-driven trails (resets included, and
``step`` alone), the two backends alternating round by round, medians and their ratio. Then
the golden trails (seeds 0..golden-1 per scenario, driven by the behaviour policy so they brake,
accelerate and sometimes collide) are stepped by both backends, and every observation and info
array is compared byte for byte. Then the first-call cost of the compiled backend in a fresh
process: with an empty numba cache (compiling) and with the cache that run wrote.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from a2maml.sim import SimConfig, make_sim  # noqa: E402
from a2maml.sim.behaviour import BehaviourConfig, BehaviourPolicy  # noqa: E402
from a2maml.sim.env import ENV_IDS  # noqa: E402
from a2maml.testing import nested_leaves  # noqa: E402

SCENARIOS = ("overtaking", "left_turn", "red_light")


def bench_raw(name: str, cfg: SimConfig, frames: int, runs: int, backend: str | None = None) -> tuple[float, float]:
    """(median fps of step() only, median fps including resets)."""
    sim = make_sim(name, cfg, backend=backend)
    sim.reset(0)  # warm-up: ground texture cache, numpy code paths, compiled kernels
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


# ----------------------------------------------------------------------------------------------
def drive_trails(sim, seeds) -> tuple[int, float, float]:
    """Expert-driven trails ``seeds``: (trail-frames, seconds in all, seconds in step)."""
    n, t_step, t0 = 0, 0.0, time.perf_counter()
    for seed in seeds:
        _, info = sim.reset(seed)
        while True:
            t = time.perf_counter()
            _, _, term, trunc, info = sim.step(info["expert_brake"])
            t_step += time.perf_counter() - t
            n += 1
            if term or trunc:
                break
    return n, time.perf_counter() - t0, t_step




def same(a, b) -> bool:
    """Byte-identical arrays (dtype, shape and bits: -0.0 differs from 0.0), equal scalars."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b or (a != a and b != b)  # NaN == NaN (zone_distance without zones)


def golden_compare(name: str, cfg: SimConfig, trails: int) -> tuple[int, dict]:
    """Step trails 0..trails-1 with both backends; (trail-frames, {key: max |difference|}) over
    every observation and info leaf, the reward and the end flags."""
    sims = {b: make_sim(name, cfg, backend=b) for b in ("numpy", "numba")}
    frames, diff = 0, {}
    for seed in range(trails):
        driver = BehaviourPolicy(BehaviourConfig(), seed, cfg.episode_length)
        state = {b: {"obs": o, "info": i} for b, (o, i) in ((b, s.reset(seed)) for b, s in sims.items())}
        while True:
            frames += 1
            for (k, va), (_, vb) in zip(nested_leaves(state["numpy"]), nested_leaves(state["numba"])):
                if not same(va, vb):
                    d = np.abs(np.asarray(va, np.float64) - np.asarray(vb, np.float64))
                    key = "/".join(k)
                    diff[key] = max(diff.get(key, 0.0), float(np.nanmax(d)) if d.size else 0.0)
            info = state["numpy"]["info"]
            if info["frame"] > 0 and (state["numpy"]["terminated"] or state["numpy"]["truncated"]):
                break
            act = driver.act(info["frame"], info["expert_brake"])
            for b, s in sims.items():
                o, r, term, trunc, i = s.step(act)
                state[b] = {"obs": o, "info": i, "reward": r, "terminated": term, "truncated": trunc}
    return frames, diff


FIRST_CALL = """
import time
t0 = time.perf_counter()
from a2maml.sim import SimConfig, make_sim
t1 = time.perf_counter()
sim = make_sim("red_light", SimConfig(min_collaborators=3, max_collaborators=3), backend="{backend}")
_, info = sim.reset(0)
sim.step(info["expert_brake"])
t2 = time.perf_counter()
print(f"{{t1 - t0:.2f}} {{t2 - t1:.2f}}")
"""


def first_call(backend: str, cache_dir: str) -> tuple[float, float]:
    """(import seconds, first reset + step seconds) of a fresh process with numba's cache in ``cache_dir``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", FIRST_CALL.format(backend=backend)], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    return float(out[0]), float(out[1])


def compare(cfg: SimConfig, trails: int, rounds: int, golden: int) -> None:
    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, {rounds} rounds x {trails} expert-driven trails "
          f"per backend and scenario, backends alternating; camera {cfg.camera.height}x{cfg.camera.width}, "
          f"LiDAR {cfg.lidar.channels}x{cfg.lidar.azimuth_steps}, 4 agents, {cfg.num_background} background\n")
    print("| scenario | trail-frames | numpy fps (incl. resets) | numba fps (incl. resets) | ratio | "
          "ratio per round | numpy step fps | numba step fps | step ratio |")
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|")
    for name in SCENARIOS:
        sims = {b: make_sim(name, cfg, backend=b) for b in ("numpy", "numba")}
        for s in sims.values():  # warm-up: ground texture, kernels loaded or compiled
            drive_trails(s, [0])
        fps = {b: [] for b in sims}
        step = {b: [] for b in sims}
        for r in range(rounds):
            order = ("numpy", "numba") if r % 2 == 0 else ("numba", "numpy")
            for b in order:
                n, t_all, t_step = drive_trails(sims[b], range(1000, 1000 + trails))
                fps[b].append(n / t_all)
                step[b].append(n / t_step)
        med = {b: float(np.median(v)) for b, v in fps.items()}
        smed = {b: float(np.median(v)) for b, v in step.items()}
        per = [f"{x / y:.1f}" for x, y in zip(fps["numba"], fps["numpy"])]
        print(f"| {name} | {n} | {med['numpy']:.0f} | {med['numba']:.0f} | {med['numba'] / med['numpy']:.2f} | "
              f"{' '.join(per)} | {smed['numpy']:.0f} | {smed['numba']:.0f} | "
              f"{smed['numba'] / smed['numpy']:.2f} |")
    print(f"\nGolden trails (seeds 0-{golden - 1}, behaviour policy), numpy against numba, every observation "
          f"and info array byte for byte:")
    for name in SCENARIOS:
        frames, diff = golden_compare(name, cfg, golden)
        verdict = "identical" if not diff else "DIFFERENT: " + ", ".join(f"{k} (max |d| {v:g})"
                                                                         for k, v in sorted(diff.items()))
        print(f"- {name}: {frames} trail-frames, {verdict}")
    with tempfile.TemporaryDirectory() as cache:
        cold = first_call("numba", cache)
        warm = first_call("numba", cache)
        ref = first_call("numpy", cache)
    print(f"\nFirst reset + step of a fresh process (red_light): numba {cold[1]:.2f} s with an empty cache "
          f"(compiling), {warm[1]:.2f} s from numba's cache; numpy {ref[1]:.2f} s "
          f"(import a2maml.sim {cold[0]:.2f} / {warm[0]:.2f} / {ref[0]:.2f} s)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--no-torchrl", action="store_true")
    ap.add_argument("--backend", choices=("numba", "numpy"), default=None,
                    help="default: $A2MAML_SIM_BACKEND, else numba")
    ap.add_argument("--compare", action="store_true", help="numpy against numba in one run (see the docstring)")
    ap.add_argument("--trails", type=int, default=8, help="--compare: trails per round")
    ap.add_argument("--rounds", type=int, default=5, help="--compare: rounds per backend")
    ap.add_argument("--golden", type=int, default=6, help="--compare: golden trails per scenario")
    args = ap.parse_args()
    cfg = SimConfig(min_collaborators=3, max_collaborators=3)  # 4 agents: the worst case
    if args.compare:
        compare(cfg, args.trails, args.rounds, args.golden)
        return
    backend = make_sim(SCENARIOS[0], cfg, backend=args.backend).backend
    print(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, backend {backend}, {args.runs} runs x "
          f"{args.frames} frames, camera {cfg.camera.height}x{cfg.camera.width}, LiDAR "
          f"{cfg.lidar.channels}x{cfg.lidar.azimuth_steps}, 4 agents, {cfg.num_background} background\n")
    print("| scenario | step fps (median) | fps incl. resets | TorchRL rollout fps | raw / TorchRL |")
    print("|---|---|---|---|---|")
    ids = {v: k for k, v in ENV_IDS.items()}
    for name in SCENARIOS:
        step_fps, all_fps = bench_raw(name, cfg, args.frames, args.runs, backend)
        if args.no_torchrl:
            print(f"| {name} | {step_fps:.0f} | {all_fps:.0f} | - | - |")
            continue
        trl = bench_torchrl(ids[name], cfg, args.frames, args.runs)  # the env's default backend
        print(f"| {name} | {step_fps:.0f} | {all_fps:.0f} | {trl:.0f} | {step_fps / trl:.2f} |")


if __name__ == "__main__":
    main()
