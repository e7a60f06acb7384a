"""The brake threshold a model drives with (``eval.drive_threshold``, ``trainer.dagger_threshold``).

A rule is a fixed probability in (0, 1) ("0.5": the head's literal decision) or a named rule that
reads the validation split: ``val_rate``, the threshold at which the model brakes on the
validation frames as often as the expert does there, and ``val_drive``, the candidate of
``eval.drive_select_factors`` that finishes the most validation trails in closed loop
(``select_threshold``). No rule looks at the test split.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import typed
from ..data.generate import trail_seed
from ..data.sources import load_data
from ..evaluation import VAL_STREAM, matched_threshold, validation_probs
from ..metrics import rate_matched_threshold
from ..sim import SimConfig
from ..sim.scenarios import check_config
from .driver import drive, summarize
from .references import reference_logs

THRESHOLD_RULES = ("val_rate", "val_drive")  # or a probability in (0, 1), e.g. "0.5"
# a DAgger round drives with its model of that epoch: a closed-loop selection each round would
# cost more than the round itself, so it takes a fixed rule
DAGGER_THRESHOLD_RULES = ("val_rate",)
SELECT_OBJECTIVES = ("safe_success", "success")  # eval.drive_select_objective (best_factor)
SELECT_KEYS = ("select_", "model_threshold_factor")  # what a val_drive pass records of its choice


@dataclass(frozen=True)
class BrakeRule:
    """A brake rule as configured: ``text`` is its spelling (what drive.json records as
    ``model_threshold_rule``), ``probability`` the fixed threshold, None for a named rule."""

    text: str
    probability: float | None

    @classmethod
    def parse(cls, value, key: str = "eval.drive_threshold", rules=THRESHOLD_RULES) -> "BrakeRule":
        """The rule of a config value (a number or a name of ``rules``); a ValueError naming ``key`` otherwise."""
        if isinstance(value, BrakeRule):
            value = value.text
        text = str(value)
        try:
            probability = float(text)
        except (TypeError, ValueError):
            probability = None
        if (probability is None and text not in rules) or (probability is not None and not 0.0 < probability < 1.0):
            raise ValueError(f"{key} must be a probability in (0, 1) or one of {list(rules)}, got {text!r}")
        return cls(text, probability)

    @property
    def reads_validation(self) -> bool:
        """A named rule: it needs the validation split (data.val_trails > 0)."""
        return self.probability is None

    def __str__(self) -> str:
        return self.text


def drive_rule(cfg) -> BrakeRule:
    """``eval.drive_threshold`` of a config."""
    return BrakeRule.parse(cfg.eval.drive_threshold)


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
        val = load_data(cfg.data, cfg.scenario).val
    if val is None:
        raise ValueError(f"eval.drive_threshold={rule} needs a validation split (data.val_trails > 0)")
    return val


def brake_threshold(rule, cfg, model, corruption, val=None) -> float:
    """The brake probability above which the model brakes while driving under ``rule`` (a
    BrakeRule or its spelling). ``val_rate``: the (1 - brake rate) quantile of the model's brake
    probabilities on the validation frames (their own corruption draws): the class-balanced loss
    moves the 0.5 boundary towards braking, and matching the expert's rate undoes that shift.
    ``val``: the validation split when the caller holds it (else it is loaded from ``cfg``).
    ``val_drive`` needs the simulator and the config: ``select_threshold``."""
    rule = BrakeRule.parse(rule)
    if rule.probability is not None:
        return rule.probability
    if rule.text == "val_drive":
        if cfg is None:  # a DAgger round (trainer.dagger_threshold takes DAGGER_THRESHOLD_RULES only)
            raise ValueError(f"the brake rule val_drive needs the run's config; here use one of "
                             f"{list(DAGGER_THRESHOLD_RULES)} or a probability")
        return select_threshold(cfg, model, corruption, val)[0]
    val = _validation_split(cfg, val, rule.text)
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
