"""Gathering a sweep: every finished run's result files, the grid Hydra was asked for, and the jobs
that started and did not finish."""
from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from a2maml.byte_curve import CURVE_PREFIX
from a2maml.data.controls import CONTROL_PREFIX
from a2maml.data.metadata_control import METADATA_FILE, METADATA_PREFIX
from a2maml.identity import RunKey
from a2maml.metrics import MATCHED_PREFIX
from a2maml.results import ResultFileError, read_json, read_result, run_results
from trainers.report.paper import DRIVE_KEYS, DRIVE_RULE


def gather(root: Path, problems: list | None = None) -> list[dict]:
    """Every run's metrics.json; control keys it lacks come from the run's controls.json (written by
    ``python -m trainers.evaluate`` for runs trained before the controls) when its fingerprint matches.
    A result file that cannot be used (torn, not a JSON object, a non-finite number, a value of the
    wrong type, not a regular file) is left out and appended to ``problems`` as (path, reason); the
    run's other files and the other runs are read as usual."""
    problems = [] if problems is None else problems
    runs = []
    for path, m in run_results(root):
        if isinstance(m, ResultFileError):
            problems.append((path, str(m)))
            for sibling in ("controls.json", METADATA_FILE, "drive.json"):  # listed too when damaged
                _optional(path.with_name(sibling), problems)
            continue
        controls = _optional(path.with_name("controls.json"), problems)
        if controls.get("fingerprint") == m.get("fingerprint"):
            # what trainers.evaluate adds: the controls, budgets, localisation errors, the
            # metrics at the validation-matched brake rate and the accuracy-per-byte curve
            prefixes = tuple(f"{p}_" for p in CONTROL_PREFIX.values()) + ("budget", "pose_error",
                                                                             f"{MATCHED_PREFIX}_", f"{CURVE_PREFIX}_")
            m.update({k: v for k, v in controls.items() if k.startswith((*prefixes, METADATA_PREFIX)) and k not in m})
        # the metadata control of the run's dataset (python -m trainers.metadata_control <runs dir>)
        metadata = _optional(path.with_name(METADATA_FILE), problems)
        if metadata.get("fingerprint") == m.get("fingerprint"):
            m.update({k: v for k, v in metadata.items() if k.startswith(METADATA_PREFIX) and k not in m})
        m.update(drive_metrics(path.parent, m.get("fingerprint"), problems))
        m["_dir"] = str(path.parent)
        runs.append(m)
    return runs


def _optional(path: Path, problems: list) -> dict:
    """A run's optional result file ({} when absent; a damaged one is listed in ``problems``)."""
    if not os.path.lexists(path):
        return {}
    try:
        return read_result(path)
    except ResultFileError as err:
        problems.append((path, str(err)))
        return {}


def drive_metrics(run_dir: Path, fingerprint: str | None, problems: list | None = None) -> dict:
    """The closed-loop rows of a run's drive.json (trainers/drive.py, a2maml/closed_loop): the model's only when the
    model that drove is the run's (same fingerprint), the model-free references always."""
    drive = _optional(run_dir / "drive.json", [] if problems is None else problems)
    keep = [k for k in DRIVE_KEYS if k in drive and isinstance(drive[k], (int, float))]
    if drive.get("fingerprint") != fingerprint:
        return {k: float(drive[k]) for k in keep if not k.startswith("model_")}
    out = {k: float(drive[k]) for k in keep}
    if isinstance(drive.get("model_threshold_rule"), str):  # the brake rule the model drove with
        out[DRIVE_RULE] = drive["model_threshold_rule"]
    return out


def _sweeper_params(hydra_cfg) -> dict:
    return OmegaConf.to_container(hydra_cfg.sweeper.params) if hydra_cfg.sweeper.get("params") else {}


def _launch_grid(hydra_cfg, job_cfg) -> list[dict]:
    """The combinations of one Hydra launch: its sweeper params and comma overrides over the job config."""
    params = _sweeper_params(hydra_cfg)
    for override in hydra_cfg.overrides.task:
        key, _, value = override.partition("=")
        key = key.lstrip("+")
        # a comma list sweeps; a single value that names a sweeper axis narrows it (seed=0 on
        # +experiment=table1 runs one seed, not four: no phantom missing runs)
        if ("," in value or key in params) and not key.startswith("hydra"):
            params[key] = value
    base = {"method": job_cfg.method.name, "scenario": job_cfg.scenario.name, "corruption.p": job_cfg.corruption.p,
            "seed": job_cfg.seed}
    axes = {k: [v.strip() for v in str(vals).split(",")] for k, vals in params.items()}
    keys = list(axes)
    grid = []
    for combo in itertools.product(*(axes[k] for k in keys)):
        point = {**base, **dict(zip(keys, combo))}
        grid.append({"method": str(point["method"]), "scenario": str(point["scenario"]),
                     "p": float(point["corruption.p"]), "seed": int(point["seed"])})
    return grid


def expected_grid(root: Path, problems: list | None = None) -> list[dict] | None:
    """The union of the sweeps' combinations (None when no launch left a record).

    Hydra keeps one ``multirun.yaml`` per sweep directory, so when several
    presets share a directory (table1, table2 and noise_sweep with
    ``skip_done=true``) only the last launch is there; every job's
    ``.hydra/hydra.yaml`` keeps its own launch's sweeper params, so those are
    read too.
    """
    problems = [] if problems is None else problems
    sources = [(cfg.hydra, cfg) for cfg in (_load_yaml(f, problems) for f in sorted(root.rglob("multirun.yaml")))
               if cfg is not None]
    seen_launches = set()
    for hydra_file in sorted(root.rglob(".hydra/hydra.yaml")):
        hydra_yaml = _load_yaml(hydra_file, problems)
        job_file = hydra_file.with_name("config.yaml")
        job_cfg = _load_yaml(job_file, problems) if job_file.is_file() else None
        if hydra_yaml is None or job_cfg is None:
            continue
        hydra_cfg = hydra_yaml.hydra
        params = _sweeper_params(hydra_cfg)
        fixed = {k: str(OmegaConf.select(job_cfg, k)) for k in ("method.name", "scenario.name", "corruption.p", "seed")
                 if k.split(".")[0] not in params and k not in params}
        launch = (json.dumps(params, sort_keys=True), json.dumps(fixed, sort_keys=True))
        if launch not in seen_launches:  # one grid per launch, not per job
            seen_launches.add(launch)
            sources.append((hydra_cfg, job_cfg))
    if not sources:
        return None
    grid = [point for hydra_cfg, job_cfg in sources for point in _launch_grid(hydra_cfg, job_cfg)]
    unique = {tuple(sorted(g.items())): g for g in grid}
    return list(unique.values())


def _load_yaml(path: Path, problems: list):
    """A Hydra record of the sweep (multirun.yaml, .hydra/*.yaml), None (listed in ``problems``) when unusable."""
    try:
        if not path.is_file():
            raise ValueError("not a regular file")
        cfg = OmegaConf.load(path)
        if not isinstance(cfg, DictConfig) or ("hydra" not in cfg and path.name != "config.yaml"):
            raise ValueError("not a Hydra record (no hydra: section)")
        return cfg
    except Exception as err:  # noqa: BLE001 - a torn YAML file raises yaml's or OmegaConf's own errors
        problems.append((path, f"{path} cannot be read as a Hydra record ({str(err).splitlines()[0][:200]}); "
                               "the expected grid leaves its launch out"))
        return None


def unfinished_jobs(root: Path) -> dict:
    """The run directories under ``root`` whose job started (``job.json``, trainers/cluster.py) but
    wrote no ``metrics.json``, keyed like the expected grid; the newest record wins."""
    jobs = {}
    for path in sorted(root.rglob("job.json"), key=lambda p: p.stat().st_mtime):
        if (path.parent / "metrics.json").is_file():
            continue
        try:
            job = read_json(path)
            jobs[RunKey.of(job)] = {**job, "_dir": str(path.parent)}
        except (ValueError, KeyError, TypeError, AttributeError):  # a torn or foreign job.json: not a record of ours
            continue
    return jobs


def describe_job(job: dict | None) -> str:
    """One line on why a run of the grid has no metrics: never started, failed (with its error
    and logs), or started and never finished (killed: time limit, memory, pre-emption)."""
    if job is None:
        return "never started (no run directory with a job.json)"
    logs = [job.get("log")] + [job.get("scheduler_log", {}).get(k) for k in ("stdout", "stderr")]
    where = "; log: " + ", ".join(f"`{p}`" for p in logs if p)
    if job.get("status") == "failed":
        return f"**failed** ({job.get('error', 'unknown error')}){where}"
    if job.get("status") == "done":
        return f"finished, but its metrics.json is gone (deleted or moved from `{job.get('_dir')}`)"
    slurm = f", SLURM job {job['slurm_job_id']}" if job.get("slurm_job_id") else ""
    return (f"**unfinished**: started {job.get('started', '?')} on {job.get('host', '?')}{slurm} and wrote no "
            f"metrics.json (killed, timed out or still running; `skip_done=true` reruns it){where}")
