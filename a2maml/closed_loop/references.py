"""The model-free reference drives (expert, never_brake, always_brake), cached per trail set.

They are the same for every run of a scenario's trails, so each is driven once and kept in
``<cache_dir>/drive/`` as JSON, keyed by the policy, scenario, simulator config, seeds and the code
of the simulator and of the driver (a code change drives again).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

from ..data.generate import simulator_code_hash
from ..data.storage import config_hash
from ..sim import SimConfig
from . import driver
from .driver import TrailLog, drive


def reference_logs(scenario: str, sim_cfg: SimConfig, seeds: list[int], policy: str,
                   cache_dir: str | Path | None) -> list[TrailLog]:
    """A model-free pass of ``policy`` over ``seeds``, from the cache when it holds it; without a
    cache directory it is driven every time."""
    if cache_dir is None:
        return drive(scenario, sim_cfg, seeds, policy)
    key = config_hash({"kind": "drive_reference", "policy": policy, "scenario": scenario,
                       "sim": dataclasses.asdict(sim_cfg), "seeds": [int(x) for x in seeds],
                       "code": simulator_code_hash(), "drive": hashlib.sha256(Path(driver.__file__).read_bytes()).hexdigest()})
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
