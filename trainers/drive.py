"""Closed-loop driving: a trained model brakes the ego on the run's held-out test trails.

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
these are the test seeds at driving length). The metrics and the reference rows ``expert``,
``never_brake``, ``always_brake`` are a2maml/closed_loop/driver.py's (docs/closed_loop.md).
"""
from __future__ import annotations

import csv
import functools
import json
import logging
import sys
import time
from pathlib import Path

from omegaconf import DictConfig

from a2maml.closed_loop.driver import DRIVE_FRAMES, POLICIES, REFERENCES, TrailLog, check_workers, drive_sharded, \
    summarize
from a2maml.closed_loop.references import reference_logs
from a2maml.closed_loop.thresholds import SELECT_KEYS, BrakeRule, brake_threshold, drive_rule, select_threshold
from a2maml.config import typed
from a2maml.data.generate import trail_seed
from a2maml.evaluation import TEST_STREAM, VAL_STREAM
from a2maml.identity import coordinates, fingerprint
from a2maml.metrics import json_metrics
from a2maml.results import ResultFileError, read_result, write_atomic
from a2maml.runtime import configure_allocator
from a2maml.sim import SimConfig
from a2maml.sim.scenarios import check_config
from trainers.checkpoint import CheckpointError
from trainers.cli import cli_int, one_line_errors, run_cli_args
from trainers.experiment import Experiment, load_run, run_config
from trainers.run_dir import main_rank

log = logging.getLogger("a2maml")
SPLITS = ("test", "val")
USAGE = ("usage: python -m trainers.drive run=<run dir> [policy=model|expert|never_brake|always_brake] "
         "[trails=<n>] [frames=<n>] [out=<dir>] [threshold=val_rate|val_drive|<probability>] [split=test|val] "
         "[workers=<processes, default 1>]")


def _fail(message) -> SystemExit:
    return SystemExit(f"a2maml-drive: {message}")


def _open_run(run_dir: Path, policy: str, overrides):
    """(config, model, corruption) of the run; a model-free policy needs its config only."""
    try:
        if policy == "model":
            run = load_run(run_dir, "last.pt", overrides)  # refuses another config's checkpoint
            return run.cfg, run.model, run.corruption
        return run_config(run_dir, overrides), None, None
    except (OSError, ValueError, CheckpointError) as err:
        raise _fail(err) from err


def _driving_sim(cfg: DictConfig, frames: int) -> SimConfig:
    if int(frames) < 2:
        raise _fail(f"frames must be an integer >= 2 (frames per trail), got {frames}")
    if cfg.data.source != "sim":
        raise _fail("closed-loop driving needs the built-in simulator (data.source=sim)")
    sim_cfg = typed(cfg.scenario.sim, SimConfig)
    sim_cfg.episode_length = int(frames)
    check_config(cfg.scenario.name, sim_cfg)
    return sim_cfg


def _model_pass(cfg, model, corruption, threshold, frames: int, workers: int, sim_cfg, seeds,
                split: str, val=None) -> tuple[list[TrailLog], dict]:
    """The model's drive under the brake rule ``threshold`` (default: the run's
    ``eval.drive_threshold``), and what drive.json records of its threshold. ``val``: the
    validation split when the caller holds it (else the brake rules load it)."""
    extra = {}
    try:
        rule = drive_rule(cfg) if threshold is None else BrakeRule.parse(threshold)
        if rule.text == "val_drive":  # chosen in closed loop on validation trails, recorded beside the rows
            cut, extra = select_threshold(cfg, model, corruption, val, frames=frames)
        else:
            cut = brake_threshold(rule, cfg, model, corruption, val)
    except ValueError as err:
        raise _fail(err) from err
    # the validation trails under the validation split's corruption stream (as val_rate and
    # val_drive score them), the test trails under the test split's
    logs = drive_sharded(workers, cfg.scenario.name, sim_cfg, seeds, "model", model, corruption, threshold=cut,
                         stream=VAL_STREAM if split == "val" else TEST_STREAM)
    extra.update({"model_threshold": cut, "model_threshold_rule": rule.text})
    return logs, extra


def _reference_rows(policy: str, logs, expert_logs, scenario: str, sim_cfg, seeds, cache) -> dict:
    """Every pass carries the three model-free rows (the expert is the progress reference; never
    and always braking show the trails are dangerous and solvable), so every drive.json holds the
    references the report shows beside the model rows; cached per scenario, so cheap."""
    rows = {}
    for ref in REFERENCES:
        ref_logs = expert_logs if ref == "expert" else logs if ref == policy else reference_logs(
            scenario, sim_cfg, seeds, ref, cache)
        rows.update({f"{ref}_{k}": v for k, v in summarize(ref_logs, expert_logs).items()})
    return rows


def merge_drive_record(stored: dict, metrics: dict, policy: str, trails: int, frames: int, path: Path) -> dict:
    """drive.json after a pass: one file holds one set of trails. A model pass replaces the record of
    an earlier pass's threshold choice; a reference pass on other trails than the model rows' drops
    those rows (drive the model again on these trails to get them back)."""
    if policy == "model":
        stored = {k: v for k, v in stored.items() if not k.startswith(SELECT_KEYS)}
    elif stored.get("model_trails") not in (None, trails) or stored.get("frames") not in (None, int(frames)):
        print(f"a2maml-drive: {path} held model rows on {stored.get('model_trails')} trails x {stored.get('frames')} "
              f"frames; this {policy} pass drives {trails} x {frames}, so they are dropped", file=sys.stderr)
        stored = {k: v for k, v in stored.items() if not k.startswith(("model_", "fingerprint", *SELECT_KEYS))}
    stored.update(metrics)
    return stored


def _write_csv(path: Path, logs: list[TrailLog]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(TrailLog.__dataclass_fields__))
        writer.writeheader()
        for trail in logs:
            writer.writerow(trail.__dict__)


def _check_request(policy: str, trails: int, split: str, workers: int) -> None:
    if policy not in POLICIES:
        raise _fail(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
    if trails < 1:
        raise _fail(f"trails must be >= 1, got {trails}")
    if split not in SPLITS:
        raise _fail(f"split must be one of {list(SPLITS)}, got {split!r}")
    try:
        check_workers(workers)  # before the expert's pass and the threshold, not after them
    except ValueError as err:
        raise _fail(err) from err


def drive_run(run_dir: Path | None, policy: str = "model", trails: int | None = None, out: Path | None = None,
              overrides=(), frames: int = DRIVE_FRAMES, threshold: str | None = None, split: str = "test",
              workers: int = 1, experiment: Experiment | None = None) -> dict:
    """Closed-loop evaluation of a run (or of a reference policy on its trails); writes drive.json
    (``split=val``: on the validation trails, to choose between variants, written as drive_val.json).
    ``experiment``: the run as training holds it (config, model, corruption and data in memory),
    driven without reading its config, checkpoint and data back from disk; ``overrides`` then
    must be empty (its config is the live one)."""
    if run_dir is None:
        raise _fail(f"name the run directory with run=<dir>\n{USAGE}")
    run_dir = Path(run_dir)
    if policy not in POLICIES:
        raise _fail(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
    if out is not None and Path(out).exists() and not Path(out).is_dir():  # before the drive, not after it
        raise _fail(f"out={out} is a file; out names the directory drive.json is written to")
    val = None
    if experiment is None:
        cfg, model, corruption = _open_run(run_dir, policy, overrides)
    elif overrides:
        raise ValueError("drive_run: pass overrides or a live experiment, not both")
    else:
        cfg, model, corruption = experiment.cfg, experiment.model.eval(), experiment.corruption
        val = experiment.data().val
    sim_cfg = _driving_sim(cfg, frames)
    configure_allocator(cfg)
    # the drive after training's own default, so that a later pass of another policy lands on the
    # same trails as the model rows already in drive.json
    n = int(cfg.eval.drive_trails) if trails is None else int(trails)
    _check_request(policy, n, split, workers)
    seeds = [trail_seed(int(cfg.data.seed), split, k) for k in range(n)]
    scenario, cache = cfg.scenario.name, cfg.data.get("cache_dir")
    expert_logs = reference_logs(scenario, sim_cfg, seeds, "expert", cache)
    if policy == "model":
        logs, extra = _model_pass(cfg, model, corruption, threshold, frames, workers, sim_cfg, seeds, split, val)
    else:
        logs, extra = reference_logs(scenario, sim_cfg, seeds, policy, cache), {}
    metrics = {f"{policy}_{k}": v for k, v in summarize(logs, expert_logs).items()}
    metrics.update(extra)
    metrics.update(_reference_rows(policy, logs, expert_logs, scenario, sim_cfg, seeds, cache))
    out = run_dir if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / ("drive.json" if split == "test" else f"drive_{split}.json")
    result = merge_drive_record(stored_drive(path), metrics, policy, n, frames, path)
    if policy == "model":  # which trained model drove: a retrained run invalidates the model rows
        result["fingerprint"] = fingerprint(cfg)
    coords = coordinates(cfg)
    result.update({"frames": int(frames), "scenario": scenario, "p": coords["p"], "seed": coords["seed"],
                   "method": coords["method"], "trail_seeds": seeds[:3] + (["..."] if n > 3 else [])})
    write_atomic(path, json_metrics(result))
    _write_csv(out / (f"drive_{policy}.csv" if split == "test" else f"drive_{split}_{policy}.csv"), logs)
    return result


def stored_drive(path: Path) -> dict:
    """What an earlier pass wrote to ``path`` ({} when nothing, or when the file is damaged: torn by a
    failed write, or not a drive record; it is named, and its rows are driven again)."""
    if not path.exists():
        return {}
    try:
        return read_result(path)
    except ResultFileError as err:
        log.warning("%s; its rows are driven again and the file is replaced", err)
        return {}


def _select_settings(cfg: DictConfig) -> dict:
    """The val_drive selection settings as drive.json records them."""
    return {"select_trails": int(cfg.eval.drive_select_trails),
            "select_factors": ",".join(f"{float(f):g}" for f in cfg.eval.drive_select_factors),
            "select_objective": str(cfg.eval.drive_select_objective)}


def _already_driven(cfg: DictConfig, path: Path) -> dict | None:
    """drive.json when it holds the model rows of this run, trails, frames and brake rule."""
    stored = stored_drive(path)
    if not stored:
        return None
    rule = drive_rule(cfg).text
    same = (stored.get("fingerprint") == fingerprint(cfg) and stored.get("model_trails") == int(cfg.eval.drive_trails)
            and stored.get("frames") == int(cfg.eval.drive_frames) and stored.get("model_threshold_rule") == rule
            and (rule != "val_drive" or all(stored.get(k) == v for k, v in _select_settings(cfg).items())))
    return stored if same else None


def _in_memory(experiment: Experiment | None) -> bool:
    """Whether the trained model can drive as training holds it: on the CPU, where the drive of a
    reloaded run also runs (a model trained on an accelerator is reloaded onto the CPU instead)."""
    if experiment is None or experiment.model is None:
        return False
    return all(p.device.type == "cpu" for p in experiment.model.parameters())


def drive_after_training(cfg: DictConfig, run_dir: Path, experiment: Experiment | None = None) -> dict | None:
    """With ``eval.drive=true``: the finished run's model drives ``eval.drive_trails`` test trails and
    drive.json gets its ``model_*`` and ``expert_*`` rows; a drive.json of the same run, trails,
    frames and brake rule is kept. ``experiment``: the run as training holds it, driven from memory
    (the same drive.json as a reload from its directory: tests/test_drive.py). Main rank only; None
    when off."""
    if not cfg.eval.drive or not main_rank():
        return None
    path = run_dir / "drive.json"
    stored = _already_driven(cfg, path)
    if stored is not None:
        return stored
    started = time.perf_counter()
    trails, frames, select = int(cfg.eval.drive_trails), int(cfg.eval.drive_frames), _select_settings(cfg)
    if _in_memory(experiment):
        result = drive_run(run_dir, "model", trails=trails, frames=frames, threshold=drive_rule(cfg).text,
                           experiment=experiment)
    else:  # this config's evaluation settings, not those stored with the run (a skip_done hit may bring others)
        result = drive_run(run_dir, "model", trails=trails, frames=frames, threshold=drive_rule(cfg).text,
                           overrides=(f"eval.drive_select_trails={select['select_trails']}",
                                      f"eval.drive_select_factors=[{select['select_factors']}]",
                                      f"eval.drive_select_objective={select['select_objective']}"))
    log.info("closed loop (%d trails x %d frames, %.1f s): collision %.3f, success %.3f, progress %.2f -> %s",
             trails, frames, time.perf_counter() - started, result["model_collision_rate"],
             result["model_success_rate"], result["model_progress"], path)
    return result


def main(argv: list[str] | None = None) -> None:
    parsed = run_cli_args(sys.argv[1:] if argv is None else list(argv),
                          ("run", "policy", "trails", "out", "frames", "threshold", "split", "workers"), "a2maml-drive", USAGE)
    if parsed is None:
        print(__doc__)
        return
    kv, overrides = parsed
    number = functools.partial(cli_int, kv, prog="a2maml-drive", usage=USAGE)  # the range is drive_run's one check
    with one_line_errors("a2maml-drive"):
            result = drive_run(Path(kv["run"]) if "run" in kv else None, kv.get("policy", "model"),
                           number("trails", None), Path(kv["out"]) if "out" in kv else None,
                           overrides, number("frames", DRIVE_FRAMES), kv.get("threshold"),
                           kv.get("split", "test"), number("workers", 1))
    print(json.dumps({k: v for k, v in result.items() if isinstance(v, float)}, indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
