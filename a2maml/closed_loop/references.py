"""The model-free reference drives (expert, never_brake, always_brake), cached per trail set.

They are the same for every run of a scenario's trails, so each is driven once and kept in
``<cache_dir>/drive/`` as JSON, keyed by the policy, scenario, simulator config, seeds and the code
of the simulator and of the driver (a code change drives again).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
from pathlib import Path

from ..data.generate import simulator_code_hash
from ..data.storage import config_hash
from ..results import ResultFileError, read_json, write_atomic
from ..sim import SimConfig
from . import driver
from .driver import TrailLog, drive


log = logging.getLogger("a2maml")
# no vehicle of the scenarios drives faster (the ego's target speeds are 8-15 m/s): a cached trail
# whose ego covered more than this per second was not driven by the simulator
MAX_EGO_SPEED = 60.0  # m/s
_INTS = ("trail", "seed", "frames", "brakes", "false_brakes", "expert_go_frames", "first_brake", "first_expert_brake")


def _digest(rows: list) -> str:
    return hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


def _row_problem(k: int, row, seed: int, sim_cfg: SimConfig, policy: str) -> str | None:
    """Why a cached trail cannot be a drive of ``policy`` on trail ``k`` (None: it can)."""
    if not isinstance(row, dict) or set(row) != set(TrailLog.__dataclass_fields__):
        return "not a trail record"
    if any(type(row[f]) is not int for f in _INTS) or any(type(row[f]) is not bool for f in ("collided", "reached_goal")):
        return "a field of the wrong type"
    distance, frames = row["distance"], row["frames"]
    if type(distance) not in (int, float) or not math.isfinite(distance):
        return f"distance {distance!r} is not a finite number"
    if (row["trail"], row["seed"]) != (k, seed):
        return f"trail {row['trail']} seed {row['seed']}, expected trail {k} seed {seed}"
    if not 0 <= frames <= sim_cfg.episode_length:
        return f"frames {frames} outside [0, {sim_cfg.episode_length}]"
    if not 0 <= distance <= MAX_EGO_SPEED * sim_cfg.dt * frames + 1e-6:
        return f"distance {distance} m outside [0, {MAX_EGO_SPEED * sim_cfg.dt * frames:g}] for {frames} frames"
    if not all(0 <= row[f] <= frames for f in ("brakes", "false_brakes", "expert_go_frames")):
        return "a frame count above the trail's frames"
    if not all(-1 <= row[f] < max(frames, 1) for f in ("first_brake", "first_expert_brake")):
        return "a first brake outside the trail"
    if policy == "expert" and row["collided"]:
        return "the omniscient expert collided"
    return None


def _cached(path: Path, seeds: list[int], sim_cfg: SimConfig, policy: str) -> list[TrailLog] | None:
    """The cached drive at ``path``, or None (with a warning naming the file and the reason) when it is
    torn, edited (its checksum differs) or physically impossible."""
    try:
        stored = read_json(path)
    except ResultFileError as err:
        log.warning("%s; driving it again", err)
        return None
    if isinstance(stored, list):  # the cache format before checksums: drive again, quietly
        return None
    rows = stored.get("rows") if isinstance(stored, dict) else None
    if not isinstance(rows, list) or stored.get("digest") != _digest(rows):
        log.warning("drive reference cache %s: its checksum does not match its rows (edited or damaged); "
                    "driving it again", path)
        return None
    problems = [f"trail {k}: {why}" for k, row in enumerate(rows[:len(seeds)])
                if (why := _row_problem(k, row, seeds[k], sim_cfg, policy))]
    if len(rows) != len(seeds) or problems:
        log.warning("drive reference cache %s: %s; driving it again", path,
                    "; ".join(problems[:3]) or f"{len(rows)} trails, expected {len(seeds)}")
        return None
    return [TrailLog(**r) for r in rows]


def reference_logs(scenario: str, sim_cfg: SimConfig, seeds: list[int], policy: str,
                   cache_dir: str | Path | None) -> list[TrailLog]:
    """A model-free pass of ``policy`` over ``seeds``, from the cache when it holds it; without a
    cache directory it is driven every time. A cache file carries the checksum of its rows and each
    row is checked against what a drive can produce (finite distances within what the ego can
    cover, the expert never colliding); one that fails is driven again, with a warning."""
    if cache_dir is None:
        return drive(scenario, sim_cfg, seeds, policy)
    key = config_hash({"kind": "drive_reference", "policy": policy, "scenario": scenario,
                       "sim": dataclasses.asdict(sim_cfg), "seeds": [int(x) for x in seeds],
                       "code": simulator_code_hash(), "drive": hashlib.sha256(Path(driver.__file__).read_bytes()).hexdigest()})
    path = Path(cache_dir) / "drive" / f"{scenario}-{policy}-{key}.json"
    if path.is_dir():  # before driving: the drive's result could not be stored there
        raise OSError(f"drive reference cache {path} is a directory; remove it")
    if os.path.lexists(path):
        logs = _cached(path, [int(x) for x in seeds], sim_cfg, policy)
        if logs is not None:
            return logs
    logs = drive(scenario, sim_cfg, seeds, policy)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [dataclasses.asdict(log) for log in logs]
    write_atomic(path, json.dumps({"rows": rows, "digest": _digest(rows)}))  # two runs sharing it never read half
    return logs
