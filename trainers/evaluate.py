"""Sensor-blind controls of a finished run: ``python -m trainers.evaluate run=<run dir>`` / ``a2maml-evaluate``.

    python -m trainers.evaluate run=outputs/a2maml/overtaking/p0.3/seed0
    python -m trainers.evaluate run=<run dir> eval.controls=[none] trainer.device=cpu
    python -m trainers.evaluate run=<run dir> eval.controls=[] eval.pose_errors=[0.5,1,2]  # localisation error
    python -m trainers.evaluate run=<run dir> eval.controls=[] eval.byte_curve=true  # accuracy per byte
    python -m trainers.evaluate run=<run dir> eval.controls=[] eval.heldout=true  # held-out fault families

Rebuilds the run's model from ``<run>/config.yaml`` and ``<run>/checkpoints/last.pt``
(loaded with ``weights_only=True``; a checkpoint of another config is refused),
evaluates its test split under the usual test corruption and then each control of
``eval.controls`` (a2maml/data/controls.py), writes the metrics as
``<prefix>_<metric>`` into ``<run>/controls.json`` (merged with what an earlier call
wrote there), with the threshold-dependent metrics at the validation-matched brake rate
(``matched_<metric>``, as training writes them), and prints them beside the run's own test
metrics. This is how runs
trained before the controls existed get them; the report reads ``controls.json``
where ``metrics.json`` lacks the keys.

Overrides are ``key=value`` (OmegaConf dotlist, lists as ``[a,b]``) on the run's
config. Only settings outside the fingerprint may change (``eval.*``,
``trainer.device``, ``trainer.num_threads``, ``data.cache_dir``, ...): any other
override makes the checkpoint's fingerprint differ and is refused.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import torch

from a2maml.byte_curve import check_byte_curve, evaluate_byte_curve
from a2maml.data.controls import check_controls, check_pose_errors
from a2maml.data.metadata_control import balance_settings, cached_metadata_control
from a2maml.data.storage import same_frames
from a2maml.distributed import cpu_threads
from a2maml.evaluation import TEST_STREAM, check_budgets, evaluate_budgets, evaluate_controls, evaluate_matched, \
    evaluate_pose_errors
from a2maml.heldout import check_heldout, evaluate_consistency_gate, evaluate_health_gate, evaluate_heldout
from a2maml.mc_dropout import evaluate_mc_dropout
from a2maml.identity import coordinates, fingerprint, git_commit
from a2maml.metrics import json_metrics
from a2maml.results import ResultFileError, read_result, write_atomic
from a2maml.runtime import configure_allocator
from trainers.cli import format_controls, one_line_errors, run_cli_args
from trainers.devices import resolve_device
from trainers.experiment import load_run

log = logging.getLogger("a2maml")
USAGE = ("usage: python -m trainers.evaluate run=<run dir> [eval.controls=[none,ego,shuffle_meta]] "
         "[eval.pose_errors=[0.5,1,2,4]] [key=value ...]")


def _stored(path: Path, consequence: str) -> dict:
    """A result file of the run ({} when there is none, or when it is damaged: named, with ``consequence``)."""
    if not path.exists():
        return {}
    try:
        return read_result(path)
    except ResultFileError as err:
        log.warning("%s; %s", err, consequence)
        return {}


def evaluate_run(run_dir: Path, overrides: list[str] = ()) -> dict:
    """Evaluate the controls of ``eval.controls`` on a finished run; write and return controls.json's content."""
    run_dir = Path(run_dir)
    run = load_run(run_dir, "last.pt", overrides)  # refuses another config's checkpoint
    cfg, ckpt, ckpt_path, model = run.cfg, run.checkpoint, run_dir / "checkpoints" / "last.pt", run.model
    check_controls(cfg.eval.controls)
    pose_errors = check_pose_errors(cfg.eval.pose_errors)
    check_budgets(cfg.eval.budgets, cfg.eval.budget_ranks)
    check_byte_curve(cfg.eval)  # eval.byte_curve=true: the accuracy-per-byte curve (a2maml/byte_curve.py)
    check_heldout(cfg.eval, run.corruption.config)  # eval.heldout=true: unseen fault families (a2maml/heldout.py)
    resolve_device(cfg.trainer.device)  # before the data is loaded
    config_fingerprint = fingerprint(cfg)
    threads = cpu_threads(cfg.trainer.num_threads)
    if threads > 0:
        torch.set_num_threads(threads)
    configure_allocator(cfg)
    data = run.data()
    stored = _stored(run_dir / "metrics.json", "the dataset check and the printed rows skip it")
    if stored.get("dataset") and stored["dataset"] != str(data.path) and not same_frames(stored["dataset"], data.path):
        log.warning("%s was evaluated on %s; these controls use %s (a changed simulator or data config makes a new "
                    "dataset), so they do not compare with metrics.json", run_dir, stored["dataset"], data.path)
    device = resolve_device(cfg.trainer.device)
    model.to(device)
    metrics = evaluate_controls(model, data.test, run.corruption, device, list(cfg.eval.controls),
                                int(cfg.eval.shuffle_seed), stream=TEST_STREAM, amp=bool(cfg.trainer.amp))
    metrics.update(evaluate_budgets(model, data.test, run.corruption, device, list(cfg.eval.budgets),
                                    list(cfg.eval.budget_ranks), stream=TEST_STREAM, amp=bool(cfg.trainer.amp)))
    metrics.update(evaluate_pose_errors(model, data.test, run.corruption, device, list(cfg.eval.pose_errors),
                                        stream=TEST_STREAM, amp=bool(cfg.trainer.amp)))
    metrics.update(evaluate_matched(model, data.val, data.test, run.corruption, device, bool(cfg.trainer.amp)))
    metrics.update(evaluate_byte_curve(model, data.val, data.test, run.corruption, device, cfg.eval, bool(cfg.trainer.amp)))
    metrics.update(evaluate_heldout(model, data.val, data.test, run.corruption, device, cfg.eval, bool(cfg.trainer.amp)))
    metrics.update(evaluate_health_gate(model, data.train, data.val, data.test, run.corruption, device, cfg.eval,
                                        bool(cfg.trainer.amp)))
    metrics.update(evaluate_consistency_gate(model, data.train, data.val, data.test, run.corruption, device, cfg.eval,
                                             bool(cfg.trainer.amp)))
    metrics.update(evaluate_mc_dropout(model, data.val, data.test, run.corruption, device, cfg.eval, bool(cfg.trainer.amp)))
    if cfg.eval.get("metadata_control", True):  # the dataset's metadata control (a2maml/data/metadata_control.py)
        metrics.update(cached_metadata_control(data, balance_settings(cfg.data), torch.get_num_threads()))
    out_path = run_dir / "controls.json"
    result = _stored(out_path, "the controls evaluated earlier are dropped and the file is replaced")
    if result.get("fingerprint") != config_fingerprint:
        result = {}  # another config's controls (the run directory was reused): start again
    result.update(metrics)
    result.update({
        "controls": sorted(set(result.get("controls", [])) | set(cfg.eval.controls)),
        "budgets": sorted(set(result.get("budgets", [])) | {int(b) for b in cfg.eval.budgets}),
        "pose_errors": sorted(set(result.get("pose_errors", [])) | set(pose_errors)),
        "shuffle_seed": int(cfg.eval.shuffle_seed),
        **coordinates(cfg),
        "epoch": int(ckpt["epoch"]),
        "checkpoint": str(ckpt_path.relative_to(run_dir)),
        "dataset": str(data.path),
        "commit": git_commit(),
        "fingerprint": config_fingerprint,
        "note": "test metrics of the last checkpoint under the sensor-blind controls (trainers/evaluate.py)",
    })
    write_atomic(out_path, json_metrics(result))
    return result


def main(argv: list[str] | None = None) -> None:
    parsed = run_cli_args(sys.argv[1:] if argv is None else list(argv), ("run",), "a2maml-evaluate", USAGE)
    if parsed is None:
        print(__doc__)
        return
    kv, overrides = parsed
    if "run" not in kv:
        raise SystemExit(f"a2maml-evaluate: name one run directory with run=<dir>\n{USAGE}")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    run_dir = Path(kv["run"])
    with one_line_errors("a2maml-evaluate"):
        result = evaluate_run(run_dir, overrides)
    stored = _stored(run_dir / "metrics.json", "its rows are not shown")
    shown = {**{k: v for k, v in stored.items() if isinstance(v, (int, float))}, **result}
    print(format_controls(shown, f"{result['method']} on {result['scenario']}, p={result['p']}, seed={result['seed']} "
                                 f"-> {run_dir / 'controls.json'} (the controls just evaluated; other rows from metrics.json)"))


if __name__ == "__main__":
    main()
