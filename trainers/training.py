"""Training one run, phase by phase: build, fit, score, record, drive.

``train(experiment)`` is what ``python -m trainers.train`` does inside its run directory: generate
(or find) the data, train with the common trainer, evaluate on the corrupted test split, again
under each sensor-blind control, localisation error and bandwidth budget of ``eval``, write
``config.yaml`` and ``metrics.json``, and drive in closed loop with ``eval.drive=true``.
"""
from __future__ import annotations

import logging
import time

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger

from a2maml import contract as C
from a2maml.closed_loop.dagger import DaggerAggregation, dagger_epochs
from a2maml.byte_curve import evaluate_byte_curve
from a2maml.config import typed
from a2maml.data.controls import check_controls
from a2maml.data.metadata_control import balance_settings, cached_metadata_control
from a2maml.distributed import cpu_threads
from a2maml.evaluation import VAL_STREAM, evaluate_matched, matched_metrics
from a2maml.heldout import evaluate_consistency_gate, evaluate_health_gate
from a2maml.mc_dropout import evaluate_mc_dropout
from a2maml.identity import coordinates, git_commit
from a2maml.metrics import json_metrics
from a2maml.runtime import configure_allocator
from a2maml.sim import SimConfig
from trainers.cli import format_controls, format_table
from trainers.drive import drive_after_training
from trainers.experiment import Experiment, build_model
from trainers.run_dir import finished_run, main_rank, refuse_foreign_run, start_afresh, write_atomic
from trainers.trainer import Trainer, class_balance_weight

log = logging.getLogger("a2maml")


def make_logger(cfg: DictConfig, run_dir):
    return get_logger(cfg.logger.backend, logger_name=str(run_dir), experiment_name="logs",
                      **OmegaConf.to_container(cfg.logger.kwargs, resolve=True))


def _prepare_process(cfg: DictConfig) -> list[str]:
    """Set the threads, the allocator and the seed; the controls to evaluate (the settings were
    checked before the run started: trainers.checks.check_run_config)."""
    controls = check_controls(cfg.eval.controls)
    threads = cpu_threads(cfg.trainer.num_threads)  # 0: the CPUs SLURM gave the job, else torch's default
    if threads > 0:
        torch.set_num_threads(threads)
    configure_allocator(cfg)
    torch.manual_seed(cfg.seed)
    return controls


def _dagger(exp: Experiment, data, corruption) -> DaggerAggregation | None:
    """The DAgger hook of ``trainer.dagger_rounds`` (a2maml/closed_loop/dagger.py), or None."""
    cfg, t = exp.cfg, exp.cfg.trainer
    if t.dagger_rounds and cfg.data.source != "sim":
        log.warning("trainer.dagger_rounds=%d is not applied: recorded data (data.source=%s) cannot be driven in "
                    "closed loop, so this run trains open loop only (metrics.json: dagger_rounds_run = 0)",
                    t.dagger_rounds, cfg.data.source)
        return None
    if not t.dagger_rounds:
        return None
    at = dagger_epochs(t.dagger_rounds, t.epochs)
    if len(at) < t.dagger_rounds:
        log.warning("trainer.dagger_rounds=%d with trainer.epochs=%d: %d round(s), before epoch(s) %s (a round "
                    "needs an epoch before and after it)", t.dagger_rounds, t.epochs, len(at), at)
    return DaggerAggregation(cfg.scenario.name, typed(cfg.scenario.sim, SimConfig), int(cfg.data.seed), data.val,
                             corruption, at, t.dagger_trails, t.dagger_frames, t.dagger_threshold,
                             exp.path / "dagger", exp.fingerprint)


def build_trainer(exp: Experiment, data, trainer_hooks: dict | None) -> tuple[Trainer, DaggerAggregation | None]:
    """The model (weighted by ``trainer.class_balance``), its Trainer with its hooks, and the DAgger hook."""
    cfg = exp.cfg
    num_agents = data.train.get(C.AGENTS).batch_size[1]
    weight = class_balance_weight(data.train) if cfg.trainer.class_balance else None
    exp.model = build_model(cfg, num_agents, brake_weight=weight)
    logger = make_logger(cfg, exp.path) if main_rank() else None
    trainer = Trainer(exp.model, data.train, data.test, exp.corruption, cfg.trainer, exp.path, cfg.seed,
                      exp.fingerprint, logger=logger, val=data.val)
    dagger = _dagger(exp, data, exp.corruption)
    if dagger is not None:  # the model drives and the expert labels what it visits
        trainer.register_op("pre_epoch", dagger)
    for hook, fns in (trainer_hooks or {}).items():
        for fn in fns:
            trainer.register_op(hook, fn)
    return trainer, dagger


def score_final_model(trainer: Trainer, data, cfg: DictConfig, controls: list[str]) -> tuple[dict, dict]:
    """The final model's scores besides its test metrics: (the sensor-blind controls, budgets and
    localisation errors; the validation metrics ``val_*`` and those at the validation-matched brake
    rate ``matched_*``)."""
    # The validation split (data.val_trails > 0) is where choices between variants are made;
    # the test metrics are reported, never chosen on (docs/method.md).
    out, controlled = {}, {}
    if data.val is not None:  # the last epoch already evaluated the final model on val (deterministic): reuse it
        final_val = trainer.last_val if trainer.last_val is not None else trainer.evaluate(data.val, stream=VAL_STREAM)
        out.update({f"val_{k}": v for k, v in final_val.items()})
    # The sensor-blind controls: the same test metrics with the sensors (or the metadata) taken
    # away; a result counts only where they are clearly below it (docs/results/README.md).
    controlled.update(trainer.evaluate_controls(controls, int(cfg.eval.shuffle_seed)))
    controlled.update(trainer.evaluate_budgets(cfg.eval.budgets, cfg.eval.budget_ranks))
    controlled.update(trainer.evaluate_pose_errors(cfg.eval.pose_errors))
    controlled.update(evaluate_byte_curve(trainer.method, data.val, trainer.test_td, trainer.corruption,  # eval.byte_curve
                                          trainer.device, cfg.eval, bool(cfg.trainer.amp)))
    controlled.update(trainer.evaluate_heldout(cfg.eval, data.val))  # eval.heldout: unseen fault families
    controlled.update(evaluate_health_gate(trainer.method, data.train, data.val, trainer.test_td,  # eval.health_gate
                                           trainer.corruption, trainer.device, cfg.eval, bool(cfg.trainer.amp)))
    controlled.update(evaluate_consistency_gate(trainer.method, data.train, data.val, trainer.test_td,  # eval.consistency_gate
                                                trainer.corruption, trainer.device, cfg.eval, bool(cfg.trainer.amp)))
    controlled.update(evaluate_mc_dropout(trainer.method, data.val, trainer.test_td, trainer.corruption,  # eval.mc_dropout_passes
                                          trainer.device, cfg.eval, bool(cfg.trainer.amp)))
    if cfg.eval.get("metadata_control", True):  # trees on the non-sensor inputs, once per dataset (cached)
        controlled.update(cached_metadata_control(data, balance_settings(cfg.data), torch.get_num_threads()))
    # ADR and co. once more at the validation-matched brake rate, where every method brakes as often
    # as the expert does on validation (the head's 0.5 is where the class-balanced loss left it)
    if trainer.last_scores:  # the last epoch scored the final model on both splits: no more passes
        out.update(matched_metrics(trainer.last_scores["val"], trainer.last_scores["test"]))
    else:  # a finished run resumed
        out.update(evaluate_matched(trainer.method, data.val, trainer.test_td, trainer.corruption, trainer.device,
                                    bool(cfg.trainer.amp)))
    return controlled, out


def result_record(exp: Experiment, trainer: Trainer, dagger, data, seconds: dict, started: float) -> dict:
    """What metrics.json records besides the metrics: the run, its time profile, its data and code."""
    cfg, coords = exp.cfg, coordinates(exp.cfg)
    return {
        "method": coords["method"], "scenario": coords["scenario"], "p": coords["p"],
        "corruption_mode": cfg.corruption.mode, "seed": coords["seed"],
        "epochs": int(cfg.trainer.epochs),
        "train_frames_per_s": trainer.throughput(),
        "wall_seconds": time.perf_counter() - started,
        # phases of wall_seconds: data (load or generate), fit (= train_steps + eval_passes + dagger
        # + the rest), controls (the controls' and matched-rate passes); a resumed run counts this process
        **{f"seconds_{k}": v for k, v in seconds.items()},
        "dataset": str(data.path),
        "train_split_frames": int(data.train.batch_size[0]),  # after data.balance ("frames": the test split's)
        "dagger_frames": int(trainer.train_td.batch_size[0] - data.train.batch_size[0]),  # driven and labelled
        "dagger_rounds_run": len(dagger.applied) if dagger is not None else 0,
        **{f"frames_stored_{k}": v for k, v in data.stored_frames.items()},  # before data.balance
        "parameters": sum(p.numel() for p in exp.model.parameters()),
        "commit": git_commit(),
        "fingerprint": exp.fingerprint,
        "note": "metrics of the last epoch's model on the corrupted test split (no test-set model selection)",
    }


def write_result(exp: Experiment, result: dict, has_controls: bool) -> None:
    """config.yaml first, metrics.json last and atomically: metrics.json is what marks a run finished."""
    cfg = exp.cfg
    write_atomic(exp.path / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    write_atomic(exp.path / "metrics.json", json_metrics(result))
    print(format_table(result, f"{cfg.method.name} on {cfg.scenario.name}, p={cfg.corruption.p}, "
                               f"seed={cfg.seed} -> {exp.path}"))
    if has_controls:
        print(format_controls(result, "sensor-blind controls (test split)"))


def _finished_or_fresh(exp: Experiment) -> dict | None:
    """A skip_done hit's stored metrics; otherwise the directory made ready for a new run (or a resume)."""
    done = finished_run(exp.path, exp.fingerprint) if exp.cfg.get("skip_done") else None
    if done is not None:
        log.info("skip_done: %s already holds the metrics of this exact config", exp.path)
        return done
    if not exp.cfg.get("resume"):  # resume checks the checkpoint's own fingerprint
        refuse_foreign_run(exp.path, exp.fingerprint)
        start_afresh(exp.path)
    return None


def train(exp: Experiment, trainer_hooks: dict | None = None) -> dict:
    """Train, score and record ``exp`` in its directory; its metrics (a skip_done hit: the stored ones)."""
    started = time.perf_counter()
    done = _finished_or_fresh(exp)
    if done is not None:
        drive_after_training(exp.cfg, exp.path)  # eval.drive=true on a finished run drives it if it has not yet
        return done
    cfg = exp.cfg
    controls = _prepare_process(cfg)
    data = exp.data()
    seconds = {"data": time.perf_counter() - started}  # where a run's time goes (docs/benchmarks.md)
    trainer, dagger = build_trainer(exp, data, trainer_hooks)
    fit_started = time.perf_counter()
    metrics = trainer.fit(resume=bool(cfg.resume))
    seconds["fit"] = time.perf_counter() - fit_started
    controls_started = time.perf_counter()
    if dagger is not None:  # a finished run resumed: its stored rounds, for the counts below
        dagger(trainer)
    controlled, scores = score_final_model(trainer, data, cfg, controls)
    seconds.update(controls=time.perf_counter() - controls_started, train_steps=trainer.train_seconds,
                   eval_passes=trainer.eval_seconds, dagger=dagger.seconds if dagger is not None else 0.0)
    result = {**metrics, **scores, **controlled, **result_record(exp, trainer, dagger, data, seconds, started)}
    if trainer.dist.main:
        write_result(exp, result, has_controls=bool(controlled))
    drive_after_training(cfg, exp.path, exp)  # the model and data in memory drive
    return result
