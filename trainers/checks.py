"""Values of a run's config that the schema types cannot rule out, refused before any data or model is built."""
from __future__ import annotations

import math

import torch
from omegaconf import DictConfig, OmegaConf

from a2maml.byte_curve import check_byte_curve
from a2maml.closed_loop.dagger import check_dagger
from a2maml.closed_loop.thresholds import DAGGER_THRESHOLD_RULES, BrakeRule, check_select_factors, \
    check_select_objective, drive_rule
from a2maml.config import typed
from a2maml.data.balance import BalanceConfig
from a2maml.data.controls import check_controls, check_pose_errors
from a2maml.data.corruption import CorruptionConfig
from a2maml.evaluation import check_budgets
from a2maml.heldout import check_heldout
from a2maml.runtime import check_allocator


def _check_ranges(cfg: DictConfig) -> None:
    t, d = cfg.trainer, cfg.data
    rules = [("trainer.epochs", t.epochs >= 1, "an integer >= 1"),
             ("trainer.batch_size", t.batch_size >= 1, "an integer >= 1"),
             ("trainer.lr", t.lr > 0, "> 0"),
             ("trainer.lr", math.isfinite(t.lr), "a finite number"),
             ("trainer.grad_clip", t.grad_clip >= 0, ">= 0 (0 = off)"),
             ("trainer.num_threads", t.num_threads >= 0, ">= 0 (0 = torch's default)"),
             ("data.train_trails", d.train_trails >= 1, "an integer >= 1"),
             ("data.test_trails", d.test_trails >= 1, "an integer >= 1"),
             ("data.val_trails", d.val_trails >= 0, ">= 0 (0 = no validation split)"),
             ("eval.drive_trails", cfg.eval.drive_trails >= 1, "an integer >= 1"),
             ("eval.drive_frames", cfg.eval.drive_frames >= 1, "an integer >= 1"),
             ("eval.drive_select_trails", cfg.eval.drive_select_trails >= 1, "an integer >= 1")]
    for name, ok, need in rules:
        if not ok:
            raise ValueError(f"{name} must be {need}, got {OmegaConf.select(cfg, name)!r}")


def _check_closed_loop(cfg: DictConfig) -> None:
    t, d = cfg.trainer, cfg.data
    rule = drive_rule(cfg)
    check_select_factors(cfg.eval.drive_select_factors)
    check_select_objective(cfg.eval.drive_select_objective)
    if t.dagger_rounds:
        rounds = check_dagger(t.dagger_rounds, t.epochs, t.dagger_trails, t.dagger_frames)
        dagger_rule = BrakeRule.parse(t.dagger_threshold, "trainer.dagger_threshold", DAGGER_THRESHOLD_RULES)
        if rounds and d.source == "sim" and dagger_rule.reads_validation and d.val_trails < 1:
            raise ValueError("trainer.dagger_threshold=val_rate needs a validation split (data.val_trails > 0)")
    if cfg.eval.drive and d.source == "sim" and rule.reads_validation and d.val_trails < 1:
        raise ValueError(f"eval.drive_threshold={rule} needs a validation split (data.val_trails > 0)")
    if cfg.eval.drive and d.source != "sim":
        raise ValueError(f"eval.drive=true needs the built-in simulator (data.source=sim), got data.source="
                         f"{d.source!r}: recorded data cannot be driven in closed loop")


class SettingError(ValueError):
    """A setting no run can use, refused before the run does any work; the message names the key.
    ``a2maml-train`` shows it as one line (a sweep records it in the run's job.json)."""


def check_run_config(cfg: DictConfig) -> None:
    """Refuse a config whose values no run can use, naming the key and what it must be: the ranges,
    the closed loop, the evaluation settings (a misspelt control fails now, not after training)."""
    _check_ranges(cfg)
    typed(cfg.data.balance, BalanceConfig).validate()
    check_controls(cfg.eval.controls)
    check_budgets(cfg.eval.budgets, cfg.eval.budget_ranks)
    check_byte_curve(cfg.eval)
    check_pose_errors(cfg.eval.pose_errors)
    check_heldout(cfg.eval, typed(cfg.corruption, CorruptionConfig))
    check_allocator(cfg.trainer.allocator)
    _check_closed_loop(cfg)
    if cfg.trainer.compile:
        backends = torch.compiler.list_backends(exclude_tags=())
        if cfg.trainer.compile_backend not in backends:
            raise ValueError(f"trainer.compile_backend must be one of {sorted(backends)}, "
                             f"got {cfg.trainer.compile_backend!r}")
    if cfg.data.source != "sim" and float(cfg.method.get("hazard_map_weight", 0.0) or 0.0) > 0:
        raise ValueError(f"method.hazard_map_weight={cfg.method.hazard_map_weight} trains on the built-in "
                         f"simulator's hazard returns, which data.source={cfg.data.source!r} does not record: pass "
                         "method.hazard_map_weight=0")
