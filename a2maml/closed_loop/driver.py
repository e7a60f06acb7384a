"""The closed-loop driver: a policy brakes the ego on simulator trails, all trails in lockstep.

At every frame the policy decides brake / go from what the ego's fleet observes; a model sees the
frames of every trail still driving as one batch, with the run's sensor corruption applied online
and keyed by (trail, frame), so every method faces the identical faults. Metrics over trails
(``summarize``): ``collision_rate``; ``success_rate`` (no collision, and the ego drove at least
``SUCCESS_PROGRESS`` of the expert's distance on the trail: stopping for good is not finishing);
``goal_rate`` (left the last commit zone without a collision); ``progress`` (metres driven / the
expert's metres on the same trail, so "always brake" cannot win); ``false_brake_rate`` (frames
braked while the expert would not brake, over frames the expert would not brake);
``brake_margin`` (frames by which the first brake precedes the expert's first brake, over trails
where both brake). The reference policies ``expert``, ``never_brake``, ``always_brake`` need no
model (docs/closed_loop.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from .. import contract as C
from ..config import EvalConfig
from ..data.generate import SCENARIO_IDS
from ..evaluation import TEST_STREAM
from ..models.inference import fold_batch_norm
from ..sim import SimConfig, make_sim
from .frames import frames_from_obs, label_frames

REFERENCES = ("expert", "never_brake", "always_brake")  # model-free policies: the reference rows
POLICIES = ("model", *REFERENCES)
DRIVE_FRAMES = EvalConfig.drive_frames  # 10 s: every conflict of a trail falls inside it
SUCCESS_PROGRESS = 0.8  # a trail is finished when the ego drove 80 % of the expert's distance on it


@dataclass
class TrailLog:
    trail: int
    seed: int
    frames: int = 0
    collided: bool = False
    distance: float = 0.0  # metres the ego drove
    brakes: int = 0
    false_brakes: int = 0  # braked where the expert would not
    expert_go_frames: int = 0  # frames where the expert would not brake
    first_brake: int = -1
    first_expert_brake: int = -1
    reached_goal: bool = False  # the ego left its last commit zone (passed the conflict)


@dataclass
class TracePoint:
    """The ego and the hazard in world coordinates (metres) at one frame, and the action taken."""
    frame: int
    ego_x: float
    ego_y: float
    hazard_x: float  # NaN when the trail has no hazard
    hazard_y: float
    brake: int
    collided: bool = False


def trace_point(sim, frame: int, brake: int, collided: bool = False) -> TracePoint:
    x, y, _ = sim.poses()
    h = sim.trail.hazard
    hx, hy = (float(x[h]), float(y[h])) if h >= 0 else (math.nan, math.nan)
    return TracePoint(frame, float(x[0]), float(y[0]), hx, hy, int(brake), collided)


def _reference_actions(policy: str, expert: np.ndarray) -> np.ndarray:
    if policy == "expert":
        return expert
    return (np.ones if policy == "always_brake" else np.zeros)(len(expert), np.int64)


def _model_actions(model, td: TensorDict, corruption, stream: int, device, threshold: float) -> np.ndarray:
    if corruption is not None:
        td = corruption(td, stream=stream)
    with torch.inference_mode():  # no autograd bookkeeping at all (td is not kept after the step)
        logit = model(td.to(device)).get(C.LOGIT).float().cpu()
    if not bool(torch.isfinite(logit).all()):
        raise ValueError("the model predicted a non-finite logit while driving; refusing to score it")
    return (torch.sigmoid(logit) > threshold).numpy().astype(np.int64)


def _count_action(log: TrailLog, info: dict, action: int, expert_brakes: int) -> None:
    """The brake statistics of one frame's decision."""
    if expert_brakes and log.first_expert_brake < 0:
        log.first_expert_brake = int(info["frame"])
    if action:
        log.brakes += 1
        if log.first_brake < 0:
            log.first_brake = int(info["frame"])
    if not expert_brakes:
        log.expert_go_frames += 1
        log.false_brakes += action


def _step(sim, log: TrailLog, action: int, trace: list[TracePoint] | None, frame: int):
    """Step one trail's simulator with ``action``; its next (obs, info), or None once it ended."""
    if trace is not None:
        trace.append(trace_point(sim, frame, action))
    s0 = float(sim.s[0])
    obs, _, terminated, truncated, info = sim.step(action)
    log.distance += float(sim.s[0]) - s0
    log.frames += 1
    if terminated and info.get("collision"):
        log.collided = True
        if trace is not None:  # where it ended
            trace.append(trace_point(sim, int(info["frame"]), action, collided=True))
    if terminated or truncated:
        zones = sim.trail.zones
        log.reached_goal = bool(not log.collided and zones and sim.s[0] >= zones[-1][1])
        return None
    return obs, info


def drive(scenario: str, sim_cfg: SimConfig, seeds: list[int], policy: str, model=None, corruption=None,
          device: torch.device = torch.device("cpu"), threshold: float = 0.5,
          trace: list[list[TracePoint]] | None = None, stream: int = TEST_STREAM,
          record: list[TensorDict] | None = None, record_every: int = 1, first_trail: int = 0) -> list[TrailLog]:
    """Drive every trail of ``seeds`` in lockstep with ``policy``; one TrailLog per trail.
    ``trace``: one list per trail, filled with a TracePoint per frame (the filmstrip's input).
    ``stream``: the corruption stream of the model's input (the test split's by default).
    ``record``: a list that gets, every ``record_every``-th frame, the uncorrupted frames of the
    trails still driving with the expert's labels (``label_frames``; a2maml/closed_loop/dagger.py).
    ``first_trail``: the index of ``seeds[0]`` among the trails of the split (a shard of
    ``drive_sharded``), which keys the corruption and names the trail in its log."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
    if policy == "model" and model is None:
        raise ValueError("policy=model needs a trained model (run=<run dir>)")
    sims = [make_sim(scenario, sim_cfg) for _ in seeds]
    logs = [TrailLog(first_trail + k, s) for k, s in enumerate(seeds)]
    state = [sim.reset(s) for sim, s in zip(sims, seeds)]  # (obs, info) per trail
    live = list(range(len(sims)))
    if model is not None:
        # a copy with BatchNorm folded into the convolutions: the same decisions, fewer operations
        model = fold_batch_norm(model.eval().to(device))
    while live:
        infos = [state[k][1] for k in live]
        expert = np.array([int(i["expert_brake"]) for i in infos])
        td = None
        if policy == "model" or record is not None:
            td = frames_from_obs([state[k][0] for k in live], [first_trail + k for k in live], [i["frame"] for i in infos],
                                 SCENARIO_IDS[scenario], sim_cfg.episode_length)
            if record is not None:
                keep = [j for j, i in enumerate(infos) if int(i["frame"]) % record_every == 0]
                if keep:
                    record.append(label_frames(td[torch.tensor(keep)].clone(), [infos[j] for j in keep]))
        act = (_model_actions(model, td, corruption, stream, device, threshold) if policy == "model"
               else _reference_actions(policy, expert))
        still = []
        for j, k in enumerate(live):
            _count_action(logs[k], infos[j], int(act[j]), expert[j])
            state[k] = _step(sims[k], logs[k], int(act[j]), trace[k] if trace is not None else None,
                             int(infos[j]["frame"]))
            if state[k] is not None:
                still.append(k)
        live = still
    return logs


# what the forked shard workers of drive_sharded drive with (inherited through fork, never pickled)
_SHARD_CONTEXT: dict = {}


def _drive_shard(bounds: tuple[int, int]) -> list[TrailLog]:
    c = _SHARD_CONTEXT
    torch.set_num_threads(1)
    a, b = bounds
    return drive(c["scenario"], c["sim_cfg"], c["seeds"][a:b], c["policy"], c["model"], c["corruption"],
                 threshold=c["threshold"], stream=c["stream"], first_trail=a)


def check_workers(workers) -> None:
    """``workers`` of drive_sharded: an integer >= 1, or a ValueError naming it."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")


def drive_sharded(workers: int, scenario: str, sim_cfg: SimConfig, seeds: list[int], policy: str, model=None,
                  corruption=None, threshold: float = 0.5, stream: int = TEST_STREAM) -> list[TrailLog]:
    """``drive`` over ``workers`` contiguous shards of the trails, each in a forked process of one
    torch thread (the simulators step one trail at a time, two thirds of a drive: docs/benchmarks.md),
    logs in trail order. Every trail keeps its index, so its corruption draws are the ones of
    ``workers=1``; the model sees smaller batches, which changes its outputs at most by float rounding.
    For a lone drive on a multi-core machine; a sweep's workers already fill the cores."""
    check_workers(workers)
    workers = min(workers, len(seeds))
    if workers <= 1:
        return drive(scenario, sim_cfg, seeds, policy, model, corruption, threshold=threshold, stream=stream)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    cuts = np.linspace(0, len(seeds), workers + 1).round().astype(int).tolist()
    _SHARD_CONTEXT.update(scenario=scenario, sim_cfg=sim_cfg, seeds=list(seeds), policy=policy, model=model,
                          corruption=corruption, threshold=threshold, stream=stream)
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            shards = list(pool.map(_drive_shard, list(zip(cuts[:-1], cuts[1:]))))
    finally:
        _SHARD_CONTEXT.clear()
    return [log for shard in shards for log in shard]


def summarize(logs: list[TrailLog], expert_logs: list[TrailLog]) -> dict[str, float]:
    """The closed-loop metrics of one policy over trails (module docstring)."""
    n = len(logs)
    ratio = [log.distance / max(ref.distance, 1e-6) for log, ref in zip(logs, expert_logs)]
    success = [not log.collided and r >= SUCCESS_PROGRESS for log, r in zip(logs, ratio)]
    go = sum(log.expert_go_frames for log in logs)
    margins = [log.first_expert_brake - log.first_brake for log in logs
               if log.first_brake >= 0 and log.first_expert_brake >= 0]
    nan = float("nan")
    return {
        "trails": n,
        "collision_rate": sum(log.collided for log in logs) / n,
        "success_rate": sum(success) / n,
        "goal_rate": sum(log.reached_goal for log in logs) / n,
        "progress": float(np.mean(ratio)),
        "false_brake_rate": sum(log.false_brakes for log in logs) / go if go else nan,
        "brake_margin": float(np.mean(margins)) if margins else nan,
    }
