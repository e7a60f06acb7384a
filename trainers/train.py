"""Train and evaluate one method on one scenario: ``python -m trainers.train`` / ``a2maml-train``.

    python -m trainers.train                                   # A2MAML, overtaking, p=0.3, quick preset
    python -m trainers.train method=v2x_vit scenario=left_turn corruption.p=0.5 seed=2
    python -m trainers.train -m method=a2maml,single_agent seed=0,1,2,3
    torchrun --nproc_per_node=2 -m trainers.train trainer.epochs=2

Generates the scenario's dataset when it is missing, trains with the common
trainer, evaluates on the corrupted test split, and again under each
sensor-blind control of ``eval.controls`` (``sensors_none_*``, ``sensors_ego_*``,
``shuffle_meta_*``; a2maml/data/controls.py), writes ``metrics.json`` and the
resolved ``config.yaml`` into the run directory and prints a metrics table.
"""
from __future__ import annotations

import hashlib
import json
import contextlib
import logging
import os
import subprocess
import re
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from a2maml import contract as C
from a2maml.config import register_configs
from a2maml.data.controls import CONTROL_PREFIX, check_controls, check_pose_errors, pose_error_prefix
from a2maml.metrics import json_metrics, read_metrics
from a2maml.distributed import adopt_slurm_ddp, cpu_threads, world_size
from a2maml.runtime import check_allocator, configure_allocator
from trainers.cluster import failure_record, job_record
from trainers.experiment import build_corruption, build_model
from a2maml.data.sources import load_data
from trainers.trainer import VAL_STREAM, Trainer, check_budgets, class_balance_weight, evaluate_matched, \
    matched_metrics

# absolute, so the app finds its configs from any working directory (console scripts too)
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")

log = logging.getLogger("a2maml")
register_configs()

# config entries that do not change the trained model (excluded from the checkpoint fingerprint).
# ``eval`` (the sensor-blind controls) is evaluation only: it adds keys to metrics.json but trains
# nothing differently, so a checkpoint serves any eval setting (trainers/evaluate.py relies on it)
# and runs from before the controls keep their fingerprint. A skip_done hit returns the stored
# metrics as they are; `python -m trainers.evaluate run=<dir>` adds missing controls (controls.json).
_NOT_RESULTS = ("trainer.progress", "trainer.device", "trainer.num_threads", "trainer.allocator", "logger", "resume", "skip_done", "run_dir",
                "data.progress", "data.cache_dir", "eval")


# keys added after runs were published, with the value that reproduces those runs: at that value
# a key is left out of the fingerprint, so earlier runs (whose config.yaml lacks it) keep theirs
# and skip_done / resume / evaluation still find them; any other value is a different result
_ADDED_KEYS = {"method.selection_supervision": 0.0, "method.clean_pass_norm": "own", "encoder.rgb.u_stats": False, "encoder.rgb.u_hidden": 0,
               "method.selection_supervision_balanced": False, "method.clean_pass_sources": "all",
               "method.selection_target": "corrupted", "method.selection_error_threshold": 1.0,
               "corruption.message_p": 0.0, "scenario.sim.lookout": False,
               "scenario.sim.lookout_always": False, "method.hazard_map_weight": 0.0}  # faults in the messages (session 17); off, the other fields are left out


def fingerprint(cfg: DictConfig) -> str:
    c = OmegaConf.to_container(cfg, resolve=True)
    for dotted in _NOT_RESULTS:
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
    for dotted, unchanged in _ADDED_KEYS.items():
        *path, leaf = dotted.split(".")
        node = c
        for name in path:
            node = node.get(name) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf in node and node[leaf] == unchanged:
            del node[leaf]
    world = world_size()
    if world > 1:  # DDP trains on other batches: not the one-process run's result (single runs keep their hash)
        c["world_size"] = world
    return hashlib.sha256(json.dumps(c, sort_keys=True, default=str).encode()).hexdigest()[:16]


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def make_logger(cfg: DictConfig, run_dir: Path):
    from torchrl.record.loggers import get_logger

    return get_logger(cfg.logger.backend, logger_name=str(run_dir), experiment_name="logs",
                      **OmegaConf.to_container(cfg.logger.kwargs, resolve=True))


def finished_run(run_dir: Path, config_fingerprint: str) -> dict | None:
    """The stored metrics of a finished run of the same config in ``run_dir``, else None.

    Lets the Table-1, Table-2 and noise-sweep presets share one sweep directory:
    a run that two presets both name (A2MAML at p = 0.3, say) is trained once.
    A run of another config in the same directory is an error, not a silent skip.
    """
    path = run_dir / "metrics.json"
    if not path.is_file():
        return None
    try:
        stored = read_metrics(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}): a run killed while writing it? delete it to train "
                         "this run again") from err
    if not isinstance(stored, dict) or "fingerprint" not in stored:
        log.warning("skip_done: %s predates config fingerprints; training again", path)
        return None
    if stored.get("fingerprint") != config_fingerprint:
        raise ValueError(f"{path} holds a run of another config (fingerprint {stored.get('fingerprint')} != "
                         f"{config_fingerprint}); use another hydra.sweep.dir or delete that run")
    if stored.get("commit") != git_commit():
        log.warning("skip_done: %s was trained at commit %s, the tree is at %s; the fingerprint covers the "
                    "config, not the code: delete the run if the model code changed", path, stored.get("commit"),
                    git_commit())
    return stored


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: a kill leaves the old file or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def check_run_config(cfg: DictConfig) -> None:
    """Values the schema types cannot rule out, refused before any data or model is built (issue 12)."""
    t, d = cfg.trainer, cfg.data
    rules = [("trainer.epochs", t.epochs >= 1, "an integer >= 1"),
             ("trainer.batch_size", t.batch_size >= 1, "an integer >= 1"),
             ("trainer.lr", t.lr > 0, "> 0"),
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
    check_allocator(t.allocator)
    from trainers.drive import (DAGGER_THRESHOLD_RULES, THRESHOLD_RULES, check_select_factors,
                                check_select_objective, check_threshold_rule)

    check_threshold_rule(str(cfg.eval.drive_threshold), "eval.drive_threshold")
    check_select_factors(cfg.eval.drive_select_factors)
    check_select_objective(cfg.eval.drive_select_objective)
    if t.dagger_rounds:
        from trainers.dagger import check_dagger

        rounds = check_dagger(t.dagger_rounds, t.epochs, t.dagger_trails, t.dagger_frames)
        check_threshold_rule(str(t.dagger_threshold), "trainer.dagger_threshold", DAGGER_THRESHOLD_RULES)
        if rounds and d.source == "sim" and str(t.dagger_threshold) == "val_rate" and d.val_trails < 1:
            raise ValueError("trainer.dagger_threshold=val_rate needs a validation split (data.val_trails > 0)")
    if cfg.eval.drive and d.source == "sim" and str(cfg.eval.drive_threshold) in THRESHOLD_RULES and d.val_trails < 1:
        raise ValueError(f"eval.drive_threshold={cfg.eval.drive_threshold} needs a validation split (data.val_trails > 0)")
    if cfg.eval.drive and d.source != "sim":
        raise ValueError(f"eval.drive=true needs the built-in simulator (data.source=sim), got data.source="
                         f"{d.source!r}: recorded data cannot be driven in closed loop")
    if t.compile:
        backends = torch.compiler.list_backends(exclude_tags=())
        if t.compile_backend not in backends:
            raise ValueError(f"trainer.compile_backend must be one of {sorted(backends)}, got {t.compile_backend!r}")


def refuse_foreign_run(run_dir: Path, config_fingerprint: str) -> None:
    """A run directory that holds the finished run of another config is never overwritten (issue 12, T4):
    two runs differing only in a key the default directory name omits (trainer.lr, say) would
    otherwise silently replace each other's metrics, config and checkpoints."""
    path = run_dir / "metrics.json"
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text()).get("fingerprint")
    except (json.JSONDecodeError, AttributeError):
        stored = None
    if stored is not None and stored != config_fingerprint:
        raise ValueError(f"{run_dir} holds a finished run of another config (fingerprint {stored} != "
                         f"{config_fingerprint}); set run_dir=<another directory> (or hydra.run.dir) or delete it")


def format_table(metrics: dict, title: str) -> str:
    keys = ["adr", "eir", "precision", "f1", "auroc", "ece", "package_size_kib",
            "accept_rate_clean", "accept_rate_corrupted"]
    head = "| " + " | ".join(keys) + " |"
    sep = "|" + "|".join("---" for _ in keys) + "|"
    row = "| " + " | ".join(f"{metrics.get(k, float('nan')):.3f}" for k in keys) + " |"
    return f"\n{title}\n{head}\n{sep}\n{row}\n"


def format_controls(metrics: dict, title: str, keys=("auroc", "adr", "eir")) -> str:
    """The test metrics beside each sensor-blind control present in ``metrics`` (``<prefix>_<metric>``)."""
    rows = [("sensors", "")] + [(name, f"{prefix}_") for name, prefix in CONTROL_PREFIX.items()
                                 if f"{prefix}_{keys[0]}" in metrics]
    sigmas = sorted(float(k[len("pose_error"):-len(keys[0]) - 1]) for k in metrics
                    if re.fullmatch(rf"pose_error[0-9.e+-]+_{keys[0]}", k))  # eval.pose_errors
    rows += [(f"pose error {s:g} m/deg", f"{pose_error_prefix(s)}_") for s in sigmas]
    lines = [f"\n{title}", "| control | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    lines += [f"| {name} | " + " | ".join(f"{metrics.get(pre + k, float('nan')):.3f}" for k in keys) + " |"
              for name, pre in rows]
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def run_dir_lock(run_dir: Path):
    """Only one process trains in a run directory at a time (issue 12, T11): a second one gets a
    clear error instead of writing every log row twice. The main process of a DDP job holds it
    (ranks > 0 share the directory by design); a no-op where flock does not exist."""
    if int(os.environ.get("RANK", "0")) != 0:
        yield
        return
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    with open(run_dir / ".run.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"another process is training in {run_dir} right now; wait for it or use another "
                             "run_dir") from None
        except OSError:  # file systems that refuse flock: run unlocked
            yield
            return
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def run(cfg: DictConfig, run_dir: Path | None = None, trainer_hooks: dict | None = None) -> dict:
    """Everything the Hydra app does, callable from tests with a composed config."""
    if run_dir is None:
        run_dir = Path(cfg.run_dir) if cfg.get("run_dir") else Path(HydraConfig.get().runtime.output_dir)
    # `srun -n N python -m trainers.train`: each SLURM task one DDP rank, as under torchrun
    adopt_slurm_ddp()
    run_dir.mkdir(parents=True, exist_ok=True)
    with run_dir_lock(run_dir):
        main_rank = int(os.environ.get("RANK", "0")) == 0
        # job.json: which run this is and where its logs are, so the report can list a failed
        # job with its log (trainers/cluster.py); rewritten when the job ends.
        record = {**_identity(cfg), **job_record(run_dir), "status": "running"}
        if main_rank:
            write_atomic(run_dir / "job.json", json.dumps(record, indent=2))
        try:
            check_run_config(cfg)
            result = _run(cfg, run_dir, trainer_hooks)
        except Exception as err:
            log.error("run failed: %s: %s (run directory %s)", type(err).__name__, err, run_dir)
            if main_rank:
                write_atomic(run_dir / "job.json", json.dumps(failure_record(record, err), indent=2))
            raise
        if main_rank:
            write_atomic(run_dir / "job.json", json.dumps({**record, "status": "done"}, indent=2))
        return result


def _identity(cfg: DictConfig) -> dict:
    """The sweep coordinates of a run, read without resolving anything that could fail."""
    select = lambda key: OmegaConf.select(cfg, key, default=None, throw_on_resolution_failure=False)
    return {"method": select("method.name"), "scenario": select("scenario.name"), "p": select("corruption.p"),
            "seed": select("seed")}


def _run(cfg: DictConfig, run_dir: Path, trainer_hooks: dict | None) -> dict:
    started = time.perf_counter()
    done = finished_run(run_dir, fingerprint(cfg)) if cfg.get("skip_done") else None
    if done is not None:
        log.info("skip_done: %s already holds the metrics of this exact config", run_dir)
        closed_loop(cfg, run_dir)  # eval.drive=true on a finished run drives it if it has not yet
        return done
    if not cfg.get("resume"):  # resume checks the checkpoint's own fingerprint
        refuse_foreign_run(run_dir, fingerprint(cfg))
        if (run_dir / "checkpoints" / "last.pt").is_file() and not (run_dir / "metrics.json").is_file():
            log.warning("%s holds an unfinished run (checkpoints/last.pt, no metrics.json); training from scratch. "
                        "Pass resume=true to continue it instead (issue 12, T3)", run_dir)
        # a fresh start: its log rows must not be appended to the old run's. Only the main rank
        # writes logs, so only it moves them (a DDP rank 1 once moved rank 0's new logs away)
        if int(os.environ.get("RANK", "0")) == 0 and (run_dir / "logs").is_dir():
            k = 1 + sum(1 for _ in run_dir.glob("logs.previous-*"))
            os.replace(run_dir / "logs", run_dir / f"logs.previous-{k}")
            log.warning("moved the previous run's logs of %s to logs.previous-%d", run_dir, k)
    controls = check_controls(cfg.eval.controls)  # a misspelt control fails now, not after training
    check_budgets(cfg.eval.budgets, cfg.eval.budget_ranks)
    check_pose_errors(cfg.eval.pose_errors)
    threads = cpu_threads(cfg.trainer.num_threads)  # 0: the CPUs SLURM gave the job, else torch's default
    if threads > 0:
        torch.set_num_threads(threads)
    configure_allocator(cfg)
    torch.manual_seed(cfg.seed)

    data = load_data(cfg.data, cfg.scenario)
    seconds = {"data": time.perf_counter() - started}  # where a run's time goes (docs/benchmarks.md)
    num_agents = data.train.get(C.AGENTS).batch_size[1]
    weight = class_balance_weight(data.train) if cfg.trainer.class_balance else None
    model = build_model(cfg, num_agents, brake_weight=weight)
    corruption = build_corruption(cfg)
    logger = make_logger(cfg, run_dir) if int(os.environ.get("RANK", "0")) == 0 else None
    trainer = Trainer(model, data.train, data.test, corruption, cfg.trainer, run_dir, cfg.seed,
                      fingerprint(cfg), logger=logger, val=data.val)
    t, dagger = cfg.trainer, None
    if t.dagger_rounds and cfg.data.source != "sim":
        log.warning("trainer.dagger_rounds=%d is not applied: recorded data (data.source=%s) cannot be driven in "
                    "closed loop, so this run trains open loop only (metrics.json: dagger_rounds_run = 0)",
                    t.dagger_rounds, cfg.data.source)
    elif t.dagger_rounds:  # the model drives and the expert labels what it visits (trainers/dagger.py)
        from a2maml.sim import SimConfig
        from trainers.dagger import DaggerAggregation, dagger_epochs
        from trainers.experiment import typed

        at = dagger_epochs(t.dagger_rounds, t.epochs)
        if len(at) < t.dagger_rounds:
            log.warning("trainer.dagger_rounds=%d with trainer.epochs=%d: %d round(s), before epoch(s) %s (a round "
                        "needs an epoch before and after it)", t.dagger_rounds, t.epochs, len(at), at)
        dagger = DaggerAggregation(cfg.scenario.name, typed(cfg.scenario.sim, SimConfig), int(cfg.data.seed), data.val,
                                   corruption, at, cfg.trainer.dagger_trails,
                                   cfg.trainer.dagger_frames, cfg.trainer.dagger_threshold, run_dir / "dagger",
                                   fingerprint(cfg))
        trainer.register_op("pre_epoch", dagger)
    for hook, fns in (trainer_hooks or {}).items():
        for fn in fns:
            trainer.register_op(hook, fn)
    fit_started = time.perf_counter()
    metrics = trainer.fit(resume=bool(cfg.resume))
    seconds["fit"] = time.perf_counter() - fit_started
    controls_started = time.perf_counter()
    if dagger is not None:  # a finished run resumed: its stored rounds, for the counts below
        dagger(trainer)
    # The validation split (data.val_trails > 0) is where choices between variants are made;
    # the test metrics above are reported, never chosen on (docs/method.md).
    if data.val is not None:  # the last epoch already evaluated the final model on val (deterministic): reuse it
        final_val = trainer.last_val if trainer.last_val is not None else trainer.evaluate(data.val, stream=VAL_STREAM)
        val = {f"val_{k}": v for k, v in final_val.items()}
    else:
        val = {}
    # The sensor-blind controls: the same test metrics with the sensors (or the metadata) taken
    # away; a result counts only where they are clearly below it (docs/results/README.md).
    control_metrics = trainer.evaluate_controls(controls, int(cfg.eval.shuffle_seed))
    control_metrics.update(trainer.evaluate_budgets(cfg.eval.budgets, cfg.eval.budget_ranks))
    control_metrics.update(trainer.evaluate_pose_errors(cfg.eval.pose_errors))
    # ADR and co. once more at the validation-matched brake rate, where every method brakes as often
    # as the expert does on validation (the head's 0.5 is where the class-balanced loss left it)
    if trainer.last_scores:  # the last epoch scored the final model on both splits: no more passes
        matched = matched_metrics(trainer.last_scores["val"], trainer.last_scores["test"])
    else:  # a finished run resumed
        matched = evaluate_matched(trainer.method, data.val, trainer.test_td, trainer.corruption, trainer.device,
                                   bool(cfg.trainer.amp))
    seconds.update(controls=time.perf_counter() - controls_started, train_steps=trainer.train_seconds,
                   eval_passes=trainer.eval_seconds, dagger=dagger.seconds if dagger is not None else 0.0)
    result = {
        **metrics,
        **val,
        **control_metrics,
        **matched,
        "method": cfg.method.name,
        "scenario": cfg.scenario.name,
        "p": float(cfg.corruption.p),
        "corruption_mode": cfg.corruption.mode,
        "seed": int(cfg.seed),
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
        "parameters": sum(p.numel() for p in model.parameters()),
        "commit": git_commit(),
        "fingerprint": fingerprint(cfg),
        "note": "metrics of the last epoch's model on the corrupted test split (no test-set model selection)",
    }
    if trainer.dist.main:
        # config first, metrics last and atomically: metrics.json is what marks a run finished
        write_atomic(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        write_atomic(run_dir / "metrics.json", json_metrics(result))
        print(format_table(result, f"{cfg.method.name} on {cfg.scenario.name}, p={cfg.corruption.p}, "
                                   f"seed={cfg.seed} -> {run_dir}"))
        if control_metrics:
            print(format_controls(result, "sensor-blind controls (test split)"))
    closed_loop(cfg, run_dir)
    return result


def closed_loop(cfg: DictConfig, run_dir: Path) -> dict | None:
    """With ``eval.drive=true``: the finished run's model drives ``eval.drive_trails`` test trails
    (trainers/drive.py) and drive.json gets its ``model_*`` and ``expert_*`` rows; a drive.json of
    the same run, trails and frames is kept. Main rank only; None when off."""
    if not cfg.eval.drive or int(os.environ.get("RANK", "0")) != 0:
        return None
    from trainers.drive import drive_run

    path = run_dir / "drive.json"
    trails, frames = int(cfg.eval.drive_trails), int(cfg.eval.drive_frames)
    rule, select_trails = str(cfg.eval.drive_threshold), int(cfg.eval.drive_select_trails)
    select_factors = ",".join(f"{float(f):g}" for f in cfg.eval.drive_select_factors)
    objective = str(cfg.eval.drive_select_objective)
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError:
            stored = {}
        if (stored.get("fingerprint") == fingerprint(cfg) and stored.get("model_trails") == trails
                and stored.get("frames") == frames and stored.get("model_threshold_rule") == rule
                and (rule != "val_drive" or (stored.get("select_trails") == select_trails
                                             and stored.get("select_factors") == select_factors
                                             and stored.get("select_objective") == objective))):
            return stored
    started = time.perf_counter()
    # this config's evaluation settings, not those stored with the run (a skip_done hit may bring others)
    result = drive_run(run_dir, "model", trails=trails, frames=frames, threshold=rule,
                       overrides=(f"eval.drive_select_trails={select_trails}",
                                  f"eval.drive_select_factors=[{select_factors}]",
                                  f"eval.drive_select_objective={objective}"))
    log.info("closed loop (%d trails x %d frames, %.1f s): collision %.3f, success %.3f, progress %.2f -> %s",
             trails, frames, time.perf_counter() - started, result["model_collision_rate"],
             result["model_success_rate"], result["model_progress"], path)
    return result


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float:
    result = run(cfg)
    return result["adr"]


if __name__ == "__main__":
    main()
