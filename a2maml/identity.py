"""A run's identity: the fingerprint of its config, its sweep coordinates and the code it ran.

The fingerprint names what a run trained: checkpoints, ``skip_done``, resume and every result
file of a run directory carry it, and published run directories depend on its exact value, so
any change to it must keep the output of every earlier config. ``RunKey`` is the sweep
coordinate (method, scenario, p, seed) that reports group and pair runs by, with p rounded once.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from omegaconf import DictConfig, OmegaConf

from .compat import drop_published_defaults
from .distributed import world_size

# config entries that do not change the trained model, left out of the fingerprint. ``eval`` (the
# sensor-blind controls, the closed loop) is evaluation only: it adds keys to the result files but
# trains nothing differently, so a checkpoint serves any eval setting (trainers/evaluate.py relies on
# it). A skip_done hit returns the stored metrics as they are; `python -m trainers.evaluate run=<dir>`
# adds missing controls (controls.json).
NOT_RESULT_KEYS = ("trainer.progress", "trainer.device", "trainer.num_threads", "trainer.allocator", "logger",
                   "resume", "skip_done", "run_dir", "data.progress", "data.cache_dir", "eval")

P_DIGITS = 3  # corruption probabilities are grouped at this precision (0.3 and 0.30000000000000004 agree)


def grouped_p(p) -> float:
    """A corruption probability as runs are grouped and compared by it."""
    return round(float(p), P_DIGITS)


def fingerprint(cfg: DictConfig) -> str:
    """16 hex digits naming everything in ``cfg`` that changes the trained model."""
    c = OmegaConf.to_container(cfg, resolve=True)
    for dotted in NOT_RESULT_KEYS:
        node, *rest = dotted.split(".")
        if rest:
            c.get(node, {}).pop(rest[0], None)
        else:
            c.pop(node, None)
    method = c.get("method") if isinstance(c.get("method"), dict) else {}
    if "selection_supervision" in method and not (method.get("selection") and method.get("communicate")
                                                  and not method.get("selection_oracle")):
        method["selection_supervision"] = 0.0  # no learned policy: the term is not built, its weight changes nothing
    corruption = c.get("corruption") if isinstance(c.get("corruption"), dict) else {}
    if not corruption.get("message_p"):  # no message is faulted: how they would be changes nothing
        for key in ("message_types", "pose_std_m", "pose_std_deg"):
            corruption.pop(key, None)
    drop_published_defaults(c)
    world = world_size()
    if world > 1:  # DDP trains on other batches: not the one-process run's result (single runs keep their hash)
        c["world_size"] = world
    return hashlib.sha256(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()[:16]


def git_commit() -> str:
    """The short commit of the checkout this code runs from, or "unknown"."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def coordinates(cfg: DictConfig) -> dict:
    """The sweep coordinates a result file records, p as configured (not rounded)."""
    return {"method": cfg.method.name, "scenario": cfg.scenario.name, "p": float(cfg.corruption.p),
            "seed": int(cfg.seed)}


def unresolved_coordinates(cfg: DictConfig) -> dict:
    """``coordinates`` read without resolving anything that could fail (a job's record of itself)."""
    select = lambda key: OmegaConf.select(cfg, key, default=None, throw_on_resolution_failure=False)  # noqa: E731
    return {"method": select("method.name"), "scenario": select("scenario.name"), "p": select("corruption.p"),
            "seed": select("seed")}


@dataclass(frozen=True, order=True)
class RunKey:
    """One run of a sweep: (method, scenario, p, seed), with p rounded to ``P_DIGITS``."""

    method: str
    scenario: str
    p: float
    seed: int

    def __post_init__(self):
        object.__setattr__(self, "method", str(self.method))
        object.__setattr__(self, "scenario", str(self.scenario))
        object.__setattr__(self, "p", grouped_p(self.p))
        object.__setattr__(self, "seed", int(self.seed))

    @classmethod
    def of(cls, record: Mapping) -> "RunKey":
        """The key of a result record (metrics.json, job.json, a point of the expected grid)."""
        return cls(record["method"], record["scenario"], record["p"], record["seed"])

    @classmethod
    def of_config(cls, cfg: DictConfig) -> "RunKey":
        return cls.of(coordinates(cfg))

    @property
    def group(self) -> tuple[str, str, float]:
        """(method, scenario, p): the runs a table averages over seeds."""
        return self.method, self.scenario, self.p

    def __str__(self) -> str:
        return f"{self.method} / {self.scenario} / p={self.p} / seed={self.seed}"
