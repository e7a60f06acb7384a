"""Closed-loop driving (issue 16): a trained model brakes the ego on the run's held-out test trails.

    python -m trainers.drive run=<run dir> [policy=model|expert|never_brake|always_brake]
                             [trails=<n, default the run's eval.drive_trails>] [frames=100] [out=<dir, default the run dir>]
                             [workers=<n, default 1: processes that drive shards of the trails>]

The test trails of the run's scenario (the seeds of its test split) are replayed in the built-in
simulator; at every frame the policy decides brake / go from what the ego's fleet observes, with
the run's sensor corruption applied online and keyed by (trail, frame), so every method faces
the identical faults. All trails run in lockstep and the model sees them as one batch.

Writes ``drive.json`` (``<policy>_*`` metrics) and ``drive_<policy>.csv`` (one row per trail).
Trails run ``frames`` steps (default 100, 10 s: long enough that every conflict happens inside
the trail; the recorded trails hold 40 frames, and a trail's layout depends on its length, so
these are the test seeds at driving length). Metrics, over trails: ``collision_rate``;
``success_rate`` (no collision, and the ego drove at least 80 % of the expert's distance on the
trail: stopping for good is not finishing); ``goal_rate`` (left the last commit zone without a
collision); ``progress`` (metres driven /
the expert's metres on the same trail, so "always brake" cannot win); ``false_brake_rate``
(frames braked while the expert would not brake, over frames the expert would not brake);
``brake_margin`` (frames by which the first brake precedes the expert's first brake, over
trails where both brake). The reference rows ``expert``, ``never_brake``, ``always_brake`` need
no model (docs/closed_loop.md).
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import functools
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.config import EvalConfig
from a2maml.data.generate import SCENARIO_IDS, simulator_code_hash, trail_seed
from a2maml.metrics import json_metrics, read_metrics
from a2maml.models.inference import fold_batch_norm
from a2maml.runtime import configure_allocator
from a2maml.data.storage import config_hash
from a2maml.sim import SimConfig, make_sim
from a2maml.sim.scenarios import check_config
from trainers.experiment import cli_int, load_run, run_cli_args, run_config, typed
from trainers.trainer import TEST_STREAM, VAL_STREAM, CheckpointError

REFERENCES = ("expert", "never_brake", "always_brake")  # model-free policies: the reference rows
POLICIES = ("model", *REFERENCES)
DRIVE_FRAMES = EvalConfig.drive_frames  # 10 s: every conflict of a trail falls inside it
SUCCESS_PROGRESS = 0.8  # a trail is finished when the ego drove 80 % of the expert's distance on it
USAGE = ("usage: python -m trainers.drive run=<run dir> [policy=model|expert|never_brake|always_brake] "
         "[trails=<n>] [frames=<n>] [out=<dir>] [threshold=val_rate|val_drive|<probability>] [split=test|val] "
         "[workers=<processes, default 1>]")


def frames_from_obs(observations, trail_ids, frames, scenario_id: int, episode_length: int) -> TensorDict:
    """One contract frame per env, stacked [N] (the layout of a2maml.data.generate's frames)."""
    def stack(path):
        out = []
        for obs in observations:
            x = obs
            for k in path:
                x = x[k]
            out.append(torch.as_tensor(np.asarray(x)))
        return torch.stack(out)

    agents = TensorDict({
        "rgb": {"pixels": stack(("agents", "rgb", "pixels")).to(torch.uint8),
                "available": stack(("agents", "rgb", "available")).bool()},
        "lidar": {"points": stack(("agents", "lidar", "points")).float(),
                  "mask": stack(("agents", "lidar", "mask")).bool(),
                  "available": stack(("agents", "lidar", "available")).bool()},
        "valid": stack(("agents", "valid")).bool(),
        "in_range": stack(("agents", "in_range")).bool(),
        "pose": stack(("agents", "pose")).float(),
        "speed": stack(("agents", "speed")).float(),
    }, batch_size=[len(observations), len(observations[0]["agents"]["valid"])])
    trail = torch.as_tensor(trail_ids, dtype=torch.int64)
    frame = torch.as_tensor(frames, dtype=torch.int64)
    n = len(observations)
    return TensorDict({
        C.AGENTS: agents,
        C.SCENARIO_ID: torch.full((n,), scenario_id, dtype=torch.int64),
        C.TRAIL_ID: trail, C.FRAME_ID: frame,
        C.INDEX: trail * episode_length + frame,  # the corruption key: one per (trail, frame)
    }, batch_size=[n])


def label_frames(td: TensorDict, infos) -> TensorDict:
    """Add the expert's labels of each frame's info to ``frames_from_obs``' frames: the keys
    a2maml.data.generate.frames_from_rollout stores, so driven frames can join a training split."""
    visible = torch.stack([torch.as_tensor(np.asarray(i["hazard_visible"])) for i in infos]).bool()
    td.set((C.AGENTS, "rgb", "hazard_visible"), visible[..., 0])
    td.set((C.AGENTS, "lidar", "hazard_visible"), visible[..., 1])
    td.set(C.LIDAR_HAZARD_HIT, torch.stack([torch.as_tensor(np.asarray(i["lidar_hazard_hit"])) for i in infos]).bool())
    td.set(C.LABEL, torch.tensor([float(i["expert_brake"]) for i in infos], dtype=torch.float32))
    td.set(C.HAZARD_PRESENT, torch.tensor([bool(i["hazard_present"]) for i in infos], dtype=torch.bool))
    td.set(C.ZONE_DISTANCE, torch.tensor([float(i["zone_distance"]) for i in infos], dtype=torch.float32))
    return td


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


def drive(scenario: str, sim_cfg: SimConfig, seeds: list[int], policy: str, model=None, corruption=None,
          device: torch.device = torch.device("cpu"), threshold: float = 0.5,
          trace: list[list[TracePoint]] | None = None, stream: int = TEST_STREAM,
          record: list[TensorDict] | None = None, record_every: int = 1, first_trail: int = 0) -> list[TrailLog]:
    """Drive every trail of ``seeds`` in lockstep with ``policy``; one TrailLog per trail.
    ``trace``: one list per trail, filled with a TracePoint per frame (the filmstrip's input).
    ``stream``: the corruption stream of the model's input (the test split's by default).
    ``record``: a list that gets, every ``record_every``-th frame, the uncorrupted frames of the
    trails still driving with the expert's labels (``label_frames``; trainers/dagger.py).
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
        if policy == "expert":
            act = expert
        elif policy == "never_brake":
            act = np.zeros(len(live), np.int64)
        elif policy == "always_brake":
            act = np.ones(len(live), np.int64)
        td = None
        if policy == "model" or record is not None:
            td = frames_from_obs([state[k][0] for k in live], [first_trail + k for k in live], [i["frame"] for i in infos],
                                 SCENARIO_IDS[scenario], sim_cfg.episode_length)
            if record is not None:
                keep = [j for j, i in enumerate(infos) if int(i["frame"]) % record_every == 0]
                if keep:
                    record.append(label_frames(td[torch.tensor(keep)].clone(), [infos[j] for j in keep]))
        if policy == "model":
            if corruption is not None:
                td = corruption(td, stream=stream)
            with torch.inference_mode():  # no autograd bookkeeping at all (td is not kept after the step)
                logit = model(td.to(device)).get(C.LOGIT).float().cpu()
            if not bool(torch.isfinite(logit).all()):
                raise ValueError("the model predicted a non-finite logit while driving; refusing to score it")
            act = (torch.sigmoid(logit) > threshold).numpy().astype(np.int64)
        still = []
        for j, k in enumerate(live):
            log, info, a = logs[k], infos[j], int(act[j])
            if expert[j] and log.first_expert_brake < 0:
                log.first_expert_brake = int(info["frame"])
            if a:
                log.brakes += 1
                if log.first_brake < 0:
                    log.first_brake = int(info["frame"])
            if not expert[j]:
                log.expert_go_frames += 1
                log.false_brakes += a
            if trace is not None:
                trace[k].append(trace_point(sims[k], int(info["frame"]), a))
            s0 = float(sims[k].s[0])
            obs, _, terminated, truncated, info = sims[k].step(a)
            log.distance += float(sims[k].s[0]) - s0
            log.frames += 1
            if terminated and info.get("collision"):
                log.collided = True
                if trace is not None:  # where it ended
                    trace[k].append(trace_point(sims[k], int(info["frame"]), a, collided=True))
            if terminated or truncated:
                zones = sims[k].trail.zones
                log.reached_goal = bool(not log.collided and zones and sims[k].s[0] >= zones[-1][1])
                continue
            state[k] = (obs, info)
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
    """``workers`` of drive_sharded / drive_run: an integer >= 1, or a ValueError naming it."""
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


def reference_logs(scenario: str, sim_cfg: SimConfig, seeds: list[int], policy: str,
                   cache_dir: str | Path | None) -> list[TrailLog]:
    """A model-free pass (expert, never_brake, always_brake) over ``seeds``: the same for every run
    of a scenario's trails, so it is driven once and kept in ``<cache_dir>/drive/`` as JSON, keyed
    by the policy, scenario, simulator config, seeds and the code of the simulator and of this
    module (a code change drives again). Without a cache directory it is driven every time."""
    if cache_dir is None:
        return drive(scenario, sim_cfg, seeds, policy)
    key = config_hash({"kind": "drive_reference", "policy": policy, "scenario": scenario,
                       "sim": dataclasses.asdict(sim_cfg), "seeds": [int(x) for x in seeds],
                       "code": simulator_code_hash(), "drive": hashlib.sha256(Path(__file__).read_bytes()).hexdigest()})
    path = Path(cache_dir) / "drive" / f"{scenario}-{policy}-{key}.json"
    fields = set(TrailLog.__dataclass_fields__)
    if path.is_file():
        try:
            rows = json.loads(path.read_text())
            if isinstance(rows, list) and len(rows) == len(seeds) and all(set(r) == fields for r in rows):
                return [TrailLog(**r) for r in rows]
        except (ValueError, TypeError):
            pass  # a torn or foreign file: drive again and replace it
    logs = drive(scenario, sim_cfg, seeds, policy)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps([dataclasses.asdict(log) for log in logs]))
    os.replace(tmp, path)  # atomic: two runs sharing the cache never read half a file
    return logs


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


THRESHOLD_RULES = ("val_rate", "val_drive")  # or a probability in (0, 1), e.g. "0.5"
# a DAgger round drives with its model of that epoch: a closed-loop selection each round would
# cost more than the round itself, so it takes a fixed rule
DAGGER_THRESHOLD_RULES = ("val_rate",)
SPLITS = ("test", "val")
SELECT_KEYS = ("select_", "model_threshold_factor")  # what a val_drive pass records of its choice


def check_threshold_rule(rule, name: str = "eval.drive_threshold", rules=THRESHOLD_RULES) -> float | None:
    """A brake rule's probability, or None for a named rule of ``rules``; a clear error otherwise."""
    try:
        value = float(rule)
    except (TypeError, ValueError):
        value = None
    if (value is None and rule not in rules) or (value is not None and not 0.0 < value < 1.0):
        raise ValueError(f"{name} must be a probability in (0, 1) or one of {list(rules)}, got {rule!r}")
    return value


SELECT_OBJECTIVES = ("safe_success", "success")  # eval.drive_select_objective (best_factor)


def check_select_factors(factors, name: str = "eval.drive_select_factors") -> list[float]:
    """``val_drive``'s brake-rate factors: a list of numbers > 0 that holds 1.0 (``val_rate``'s
    candidate, the reference of ``safe_success``), or a ValueError naming it."""
    try:
        values = [float(f) for f in factors]
    except (TypeError, ValueError):
        values = []
    if (not values or not all(math.isfinite(v) and v > 0 for v in values) or isinstance(factors, (str, bytes))
            or 1.0 not in values):
        raise ValueError(f"{name} must be a list of brake-rate factors > 0 that holds 1.0 (val_rate's), got {factors!r}")
    return values


def check_select_objective(objective, name: str = "eval.drive_select_objective") -> str:
    """``val_drive``'s objective, one of SELECT_OBJECTIVES, or a ValueError naming the key."""
    if objective not in SELECT_OBJECTIVES:
        raise ValueError(f"{name} must be one of {list(SELECT_OBJECTIVES)}, got {objective!r}")
    return str(objective)


def _validation_split(cfg, val, rule: str):
    if val is None:
        from a2maml.data.sources import load_data

        val = load_data(cfg.data, cfg.scenario).val
    if val is None:
        raise ValueError(f"eval.drive_threshold={rule} needs a validation split (data.val_trails > 0)")
    return val


def brake_threshold(rule: str, cfg, model, corruption, val=None) -> float:
    """The brake probability above which the model brakes while driving (``eval.drive_threshold``).

    A number in (0, 1) is used as it is ("0.5": the head's literal decision). ``val_rate``: the
    threshold at which the model brakes on the validation split's frames (under their own
    corruption draws) exactly as often as the expert does there, i.e. the (1 - brake rate)
    quantile of its brake probabilities. The class-balanced loss moves the 0.5 boundary towards
    braking; matching the expert's rate undoes that shift without looking at the test split.
    ``val``: the validation split when the caller holds it (else it is loaded from ``cfg``).
    ``val_drive`` needs the simulator: ``select_threshold``."""
    value = check_threshold_rule(rule)
    if value is not None:
        return value
    if rule == "val_drive":
        if cfg is None:  # a DAgger round (trainer.dagger_threshold takes DAGGER_THRESHOLD_RULES only)
            raise ValueError(f"the brake rule val_drive needs the run's config; here use one of "
                             f"{list(DAGGER_THRESHOLD_RULES)} or a probability")
        return select_threshold(cfg, model, corruption, val)[0]
    from trainers.trainer import matched_threshold

    val = _validation_split(cfg, val, rule)
    try:
        return matched_threshold(model, val, corruption, next(model.parameters()).device)
    except ValueError as err:
        raise ValueError(f"eval.drive_threshold=val_rate: {err}, or a fixed threshold") from None


def select_threshold(cfg, model, corruption, val=None, frames: int | None = None) -> tuple[float, dict]:
    """``eval.drive_threshold=val_drive``: the brake threshold chosen in closed loop on validation
    trails. Each factor f of ``eval.drive_select_factors`` gives a candidate, the threshold at which
    the model brakes on the validation frames f times as often as the expert does there (f = 1 is
    ``val_rate``'s); the model drives the first ``eval.drive_select_trails`` validation trails
    (``eval.drive_frames`` steps, the validation corruption stream) with each, and the candidate
    that ``best_factor`` ranks first under ``eval.drive_select_objective`` wins (the most finished
    trails; with ``safe_success``, the default, among those colliding no more than ``val_rate``'s).
    Open-loop rate matching leaves a closed-loop ego that brakes too often (docs/closed_loop.md);
    this looks for a threshold that finishes more trails, on validation trails only. Returns the
    threshold and what ``drive.json`` records of the choice (``select_f<factor>_*``: each
    candidate's threshold, success, collision and progress)."""
    factors = check_select_factors(cfg.eval.drive_select_factors)
    objective = check_select_objective(cfg.eval.drive_select_objective)  # before the drives, not after
    trails = int(cfg.eval.drive_select_trails)
    if trails < 1:
        raise ValueError(f"eval.drive_select_trails must be an integer >= 1, got {trails!r}")
    cuts = candidate_thresholds(model, _validation_split(cfg, val, "val_drive"), corruption, factors)
    sim_cfg = typed(cfg.scenario.sim, SimConfig)
    sim_cfg.episode_length = int(cfg.eval.drive_frames if frames is None else frames)
    check_config(cfg.scenario.name, sim_cfg)
    scenario = cfg.scenario.name
    seeds = [trail_seed(int(cfg.data.seed), "val", k) for k in range(trails)]
    expert_logs = reference_logs(scenario, sim_cfg, seeds, "expert", cfg.data.get("cache_dir"))
    record, rows = {}, {}
    for f, cut in zip(factors, cuts):
        logs = drive(scenario, sim_cfg, seeds, "model", model, corruption, threshold=cut, stream=VAL_STREAM)
        rows[f] = summarize(logs, expert_logs)
        record.update({f"select_f{f:g}_threshold": cut,
                       **{f"select_f{f:g}_{k}": rows[f][k] for k in ("success_rate", "collision_rate", "progress")}})
    factor = best_factor(rows, objective)
    record.update({"select_trails": trails, "select_factors": ",".join(f"{f:g}" for f in factors),
                   "select_objective": objective, "model_threshold_factor": factor})
    return cuts[factors.index(factor)], record


def candidate_thresholds(model, val, corruption, factors) -> list[float]:
    """``val_drive``'s candidates: per factor f, the threshold at which ``model`` brakes on the
    validation frames (their own corruption draws) f times as often as the expert does there."""
    from a2maml.metrics import rate_matched_threshold
    from trainers.trainer import validation_probs

    probs, labels = validation_probs(model, val, corruption, next(model.parameters()).device)
    try:
        return [rate_matched_threshold(probs, labels, factor=f) for f in factors]
    except ValueError as err:
        raise ValueError(f"eval.drive_threshold=val_drive: {err}, or a fixed threshold") from None


def best_factor(rows: dict[float, dict], objective: str = "safe_success") -> float:
    """``val_drive``'s choice among candidates (brake-rate factor -> ``summarize`` row, 1.0 among
    them): the highest success rate, ties to the fewer collisions, then to the factor nearest 1
    (``val_rate``'s). ``safe_success`` considers only the candidates that collide no more often than
    ``val_rate``'s: a lower threshold finishes more trails by braking less, and part of what it stops
    braking for are real hazards (docs/closed_loop.md); ``success`` considers every candidate."""
    check_select_objective(objective)
    if 1.0 not in rows:
        raise ValueError("val_drive's candidates must hold the factor 1.0 (val_rate's)")
    allowed = [f for f in rows if objective == "success" or rows[f]["collision_rate"] <= rows[1.0]["collision_rate"]]
    return max(allowed, key=lambda f: (rows[f]["success_rate"], -rows[f]["collision_rate"], -abs(math.log(f))))


def drive_run(run_dir: Path | None, policy: str = "model", trails: int | None = None, out: Path | None = None,
              overrides=(), frames: int = DRIVE_FRAMES, threshold: str | None = None, split: str = "test",
              workers: int = 1) -> dict:
    """Closed-loop evaluation of a run (or of a reference policy on its trails); writes drive.json
    (``split=val``: on the validation trails, to choose between variants, written as drive_val.json)."""
    if run_dir is None:
        raise SystemExit(f"a2maml-drive: name the run directory with run=<dir>\n{USAGE}")
    run_dir = Path(run_dir)
    if policy not in POLICIES:
        raise SystemExit(f"a2maml-drive: unknown policy {policy!r}; choose from {list(POLICIES)}")
    try:
        if policy == "model":
            run = load_run(run_dir, "last.pt", overrides)  # refuses another config's checkpoint
            cfg, model, corruption = run.cfg, run.model, run.corruption
        else:
            cfg, model, corruption = run_config(run_dir, overrides), None, None
    except (FileNotFoundError, CheckpointError) as err:
        raise SystemExit(f"a2maml-drive: {err}") from err
    if cfg.data.source != "sim":
        raise SystemExit("a2maml-drive: closed-loop driving needs the built-in simulator (data.source=sim)")
    configure_allocator(cfg)
    sim_cfg = typed(cfg.scenario.sim, SimConfig)
    sim_cfg.episode_length = int(frames)
    check_config(cfg.scenario.name, sim_cfg)
    # the drive after training's own default, so that a later pass of another policy lands on the
    # same trails as the model rows already in drive.json
    n = int(cfg.eval.drive_trails) if trails is None else int(trails)
    if n < 1:
        raise SystemExit(f"a2maml-drive: trails must be >= 1, got {n}")
    if split not in SPLITS:
        raise SystemExit(f"a2maml-drive: split must be one of {list(SPLITS)}, got {split!r}")
    try:
        check_workers(workers)  # before the expert's pass and the threshold, not after them
    except ValueError as err:
        raise SystemExit(f"a2maml-drive: {err}") from err
    seeds = [trail_seed(int(cfg.data.seed), split, k) for k in range(n)]
    scenario = cfg.scenario.name
    cache = cfg.data.get("cache_dir")
    expert_logs = reference_logs(scenario, sim_cfg, seeds, "expert", cache)
    extra = {}
    if policy == "model":
        rule = str(cfg.eval.drive_threshold if threshold is None else threshold)
        try:
            if rule == "val_drive":  # chosen in closed loop on validation trails, recorded beside the rows
                cut, extra = select_threshold(cfg, model, corruption, frames=frames)
            else:
                cut = brake_threshold(rule, cfg, model, corruption)
        except ValueError as err:
            raise SystemExit(f"a2maml-drive: {err}") from err
        # the validation trails under the validation split's corruption stream (as val_rate and
        # val_drive score them), the test trails under the test split's
        logs = drive_sharded(workers, scenario, sim_cfg, seeds, policy, model, corruption, threshold=cut,
                             stream=VAL_STREAM if split == "val" else TEST_STREAM)
        extra.update({"model_threshold": cut, "model_threshold_rule": rule})
    else:
        logs = reference_logs(scenario, sim_cfg, seeds, policy, cache)
    metrics = {f"{policy}_{k}": v for k, v in summarize(logs, expert_logs).items()}
    metrics.update(extra)
    # every pass carries the three model-free rows (the expert is the progress reference; never
    # and always braking show the trails are dangerous and solvable), so every drive.json holds
    # the references the report shows beside the model rows; cached per scenario, so cheap
    for ref in REFERENCES:
        ref_logs = expert_logs if ref == "expert" else logs if ref == policy else reference_logs(
            scenario, sim_cfg, seeds, ref, cache)
        metrics.update({f"{ref}_{k}": v for k, v in summarize(ref_logs, expert_logs).items()})
    out = run_dir if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / ("drive.json" if split == "test" else f"drive_{split}.json")
    result = read_metrics(path.read_text()) if path.is_file() else {}
    if policy == "model":  # a new model pass replaces the record of an earlier pass's threshold choice
        result = {k: v for k, v in result.items() if not k.startswith(SELECT_KEYS)}
    elif result.get("model_trails") not in (None, n) or result.get("frames") not in (None, int(frames)):
        # this pass rewrites the reference rows on other trails than the model's: one drive.json holds
        # one set of trails, so the model rows go (drive the model again on these trails to get them back)
        print(f"a2maml-drive: {path} held model rows on {result.get('model_trails')} trails x {result.get('frames')} "
              f"frames; this {policy} pass drives {n} x {frames}, so they are dropped", file=sys.stderr)
        result = {k: v for k, v in result.items() if not k.startswith(("model_", "fingerprint", *SELECT_KEYS))}
    result.update(metrics)
    if policy == "model":  # which trained model drove: a retrained run invalidates the model rows
        from trainers.train import fingerprint

        result["fingerprint"] = fingerprint(cfg)
    result.update({"frames": int(frames), "scenario": scenario, "p": float(cfg.corruption.p), "seed": int(cfg.seed),
                   "method": cfg.method.name, "trail_seeds": seeds[:3] + (["..."] if n > 3 else [])})
    path.write_text(json_metrics(result))
    with open(out / (f"drive_{policy}.csv" if split == "test" else f"drive_{split}_{policy}.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(TrailLog.__dataclass_fields__))
        writer.writeheader()
        for log in logs:
            writer.writerow(log.__dict__)
    return result


def main(argv: list[str] | None = None) -> None:
    parsed = run_cli_args(sys.argv[1:] if argv is None else list(argv),
                          ("run", "policy", "trails", "out", "frames", "threshold", "split", "workers"), "a2maml-drive", USAGE)
    if parsed is None:
        print(__doc__)
        return
    kv, overrides = parsed
    number = functools.partial(cli_int, kv, prog="a2maml-drive", usage=USAGE)  # the range is drive_run's one check

    result = drive_run(Path(kv["run"]) if "run" in kv else None, kv.get("policy", "model"),
                       number("trails", None), Path(kv["out"]) if "out" in kv else None,
                       overrides, number("frames", DRIVE_FRAMES), kv.get("threshold"), kv.get("split", "test"),
                       number("workers", 1))
    print(json.dumps({k: v for k, v in result.items() if isinstance(v, float)}, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
