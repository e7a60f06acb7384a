"""Cost of the checks that judge a source or a message beside the model: the health check's
descriptors and scores (a2maml/data/health.py), a decision with the health token raising u
(``eval.health_token``), the cross-agent consistency score (a2maml/data/consistency.py), and MC
dropout's score (``eval.mc_dropout_passes``, a2maml/mc_dropout.py: the same model built with
``encoder.dropout=0.1``, ``--passes`` stochastic encoder passes after the decision).

    OMP_NUM_THREADS=1 python benchmarks/bench_checks.py [--frames 64] [--agents 4] [--runs 20] [--passes 8]

Random frames at the quick preset's sensor sizes (48 x 48 camera, 16 x 64 LiDAR returns, every
sensor present) through the quick A2MAML model (``method=a2maml``, untrained: the cost does not
depend on the weights), at a batch of ``frames`` and at one frame (a decision); the median of
``runs`` timings, in ms per frame and as a ratio to the model's own forward pass measured in the
same run.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from a2maml import contract as C
from a2maml.data.consistency import consistency_scores
from a2maml.data.health import HealthGate, HealthToken
from a2maml.mc_dropout import mc_dropout_token
from a2maml.methods.base import raised_uncertainty
from a2maml.testing import random_batch
from trainers.experiment import build_model, compose


def frames(n: int, agents: int, seed: int):
    td = random_batch(n, agents, 48, 48, 16 * 64, seed=seed, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    td[C.AGENTS, "in_range"][:] = True
    for m in C.MODALITIES:
        td[C.available_key(m)][:] = True
    return td


def timed(fn, td, runs: int) -> float:
    """Median seconds per frame of ``fn(td)`` (on a fresh shallow copy each time)."""
    fn(td.clone())  # warm-up
    times = []
    for _ in range(runs):
        x = td.clone()
        t = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t)
    return statistics.median(times) / td.batch_size[0]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--passes", type=int, default=8)
    args = parser.parse_args()
    torch.manual_seed(0)
    model = build_model(compose(["preset=quick", "method=a2maml"]), args.agents).eval()
    torch.manual_seed(0)  # the same weights: dropout has no parameters
    sampled = build_model(compose(["preset=quick", "method=a2maml", "encoder.dropout=0.1"]), args.agents).eval()
    gate = HealthGate.fit(frames(256, args.agents, 1), frames(64, args.agents, 2), model.modalities)
    token = HealthToken(gate, {m: 0.0 for m in model.modalities})

    def plain(td):
        with torch.inference_mode():
            return model(td)

    def with_token(td):  # inside the context, as an evaluation pass runs (entered once per pass)
        with torch.inference_mode():
            return model(td)

    def with_mc(td):  # the decision, then the stochastic passes that score each source
        with torch.inference_mode():
            return sampled(td)

    print(f"# {platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s), torch "
          f"{torch.__version__}, {args.agents} agents, median of {args.runs}")
    print("| batch | the model (ms per frame) | with the health token | health check scores alone | "
          f"consistency scores alone | with MC dropout's score ({args.passes} passes) |")
    print("|---|---:|---:|---:|---:|---:|")
    for n in (args.frames, 1):
        td = frames(n, args.agents, 3)
        base = timed(plain, td, args.runs)
        with raised_uncertainty(model, token):
            raised = timed(with_token, td, args.runs)
        with mc_dropout_token(sampled, args.passes):
            mc = timed(with_mc, td, args.runs)
        costs = [raised, timed(gate.scores, td, args.runs), timed(consistency_scores, td, args.runs), mc]
        print(f"| {n} | {base * 1e3:.3f} | " + " | ".join(f"{c * 1e3:.3f} ({c / base:.2f}x)" for c in costs) + " |")


if __name__ == "__main__":
    main()
