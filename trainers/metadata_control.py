"""The metadata control of finished runs: ``python -m trainers.metadata_control <runs dir> [key=value ...]``.

    python -m trainers.metadata_control docs/results/table1/runs
    python -m trainers.metadata_control docs/results/table1/runs data.cache_dir=/data/cache trainer.num_threads=2

For runs that predate it, or whose directory holds no checkpoint (the published folders): per
distinct dataset of the runs under the directory (each run's ``config.yaml``: scenario, simulator,
trail counts, data seed and ``data.balance``) the dataset is generated or found in
``data.cache_dir`` (default: ``$A2MAML_CACHE``, else ``.a2maml_cache``), the control is fitted or
read from its cache (a2maml/data/metadata_control.py), and ``<run>/metadata_control.json`` is
written into each of its runs with the run's fingerprint and the dataset's name (its config hash); the report reads it where
``metrics.json`` lacks the keys. The simulator is deterministic, so a regenerated dataset holds
the run's frames; a run whose recorded frame counts differ from the regenerated dataset's (the
simulator changed since) is skipped with a warning, never given another dataset's control.
Only settings outside the dataset may be overridden (``data.cache_dir``, ``trainer.num_threads``).
"""
from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf

from a2maml.data.metadata_control import METADATA_FILE, NOTE, balance_settings, cached_metadata_control
from a2maml.data.sources import load_data
from a2maml.distributed import cpu_threads
from a2maml.identity import coordinates, git_commit
from a2maml.metrics import json_metrics
from a2maml.results import ResultFileError, run_results, write_atomic
from trainers.cli import one_line_errors
from trainers.experiment import run_config

log = logging.getLogger("a2maml")
PROG = "a2maml-metadata-control"
USAGE = "usage: python -m trainers.metadata_control <runs dir> [data.cache_dir=<dir>] [trainer.num_threads=<n>]"
OVERRIDABLE = ("data.cache_dir", "trainer.num_threads")


def dataset_groups(root: Path, overrides: list[str]) -> dict[str, list[tuple[Path, dict, object]]]:
    """The finished runs under ``root`` grouped by the dataset their config generates:
    {key: [(run dir, metrics.json, config)]}; a run whose metrics.json cannot be read is skipped."""
    groups: dict[str, list] = {}
    for path, metrics in run_results(root):
        if isinstance(metrics, ResultFileError):
            log.warning("%s; skipped", metrics)
            continue
        cfg = run_config(path.parent, overrides)
        key = json.dumps({"scenario": str(cfg.scenario.name), "sim": _plain(cfg.scenario.sim),
                          "data": {k: _plain(v) for k, v in cfg.data.items() if k not in ("cache_dir", "progress")}},
                         sort_keys=True, default=str)
        groups.setdefault(key, []).append((path.parent, metrics, cfg))
    return groups


def _plain(node):
    """A config node as plain data (the grouping key)."""
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def write_group(runs: list[tuple[Path, dict, object]]) -> int:
    """Fit (or read) the control of one dataset and write it into each of its runs; how many were written."""
    cfg = runs[0][2]
    data = load_data(cfg.data, cfg.scenario)
    result = cached_metadata_control(data, balance_settings(cfg.data), torch.get_num_threads())
    written = 0
    for run_dir, metrics, run_cfg in runs:
        differ = {k: (metrics.get(f"frames_stored_{k}"), n) for k, n in data.stored_frames.items()
                  if metrics.get(f"frames_stored_{k}") is not None and int(metrics[f"frames_stored_{k}"]) != n}
        if differ:
            log.warning("%s: its dataset held other frame counts than %s (run, regenerated: %s): the simulator "
                        "changed since; skipped", run_dir, data.path, differ)
            continue
        write_atomic(run_dir / METADATA_FILE, json_metrics({
            **result, **coordinates(run_cfg), "fingerprint": metrics.get("fingerprint"), "dataset": data.path.name,
            "commit": git_commit(), "note": NOTE}))
        written += 1
    print(f"{data.path}: fleet {result.get('metadata_fleet_auroc', float('nan')):.3f}, ego "
          f"{result.get('metadata_ego_auroc', float('nan')):.3f}, fleet + frame index "
          f"{result.get('metadata_fleet_frame_auroc', float('nan')):.3f} test AUROC -> {written} of {len(runs)} runs")
    return written


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or any(a in ("-h", "--help") for a in args):
        print(__doc__)
        return
    root, overrides = Path(args[0]), args[1:]
    bad = [o for o in overrides if o.split("=", 1)[0] not in OVERRIDABLE or "=" not in o]
    if bad or not root.is_dir():
        raise SystemExit(f"{PROG}: " + (f"only {list(OVERRIDABLE)} may be set, got {bad}" if bad
                                         else f"{root} is not a directory") + f"\n{USAGE}")
    if not any(o.startswith("data.cache_dir=") for o in overrides):
        overrides.append(f"data.cache_dir={os.environ.get('A2MAML_CACHE', '.a2maml_cache')}")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    with one_line_errors(PROG):
        groups = dataset_groups(root, overrides)
        if not groups:
            raise SystemExit(f"{PROG}: no finished run (metrics.json) under {root}")
        threads = cpu_threads(int(next(iter(groups.values()))[0][2].trainer.num_threads))
        if threads > 0:
            torch.set_num_threads(threads)
        for runs in groups.values():
            write_group(runs)


if __name__ == "__main__":
    main()
