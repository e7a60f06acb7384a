"""Gathering a sweep: every finished run's result files, the grid Hydra was asked for, and the jobs
that started and did not finish."""
from __future__ import annotations

import itertools
import json
from pathlib import Path

from omegaconf import OmegaConf

from a2maml.data.controls import CONTROL_PREFIX
from a2maml.identity import RunKey
from a2maml.metrics import MATCHED_PREFIX, read_metrics
from trainers.report.paper import DRIVE_KEYS, DRIVE_RULE


def gather(root: Path) -> list[dict]:
    """Every run's metrics.json; control keys it lacks come from the run's controls.json (written by
    ``python -m trainers.evaluate`` for runs trained before the controls) when its fingerprint matches."""
    runs = []
    for path in sorted(root.rglob("metrics.json")):
        try:
            m = read_metrics(path.read_text())
        except json.JSONDecodeError:
            continue
        extra = path.with_name("controls.json")
        if extra.is_file():
            try:
                controls = read_metrics(extra.read_text())
            except json.JSONDecodeError:
                controls = {}
            if controls.get("fingerprint") == m.get("fingerprint"):
                # what trainers.evaluate adds: the controls, budgets, localisation errors and the
                # metrics at the validation-matched brake rate
                prefixes = tuple(f"{p}_" for p in CONTROL_PREFIX.values()) + ("budget", "pose_error",
                                                                                 f"{MATCHED_PREFIX}_")
                m.update({k: v for k, v in controls.items() if k.startswith(prefixes) and k not in m})
        m.update(drive_metrics(path.parent, m.get("fingerprint")))
        m["_dir"] = str(path.parent)
        runs.append(m)
    return runs


def drive_metrics(run_dir: Path, fingerprint: str | None) -> dict:
    """The closed-loop rows of a run's drive.json (trainers/drive.py, a2maml/closed_loop): the model's only when the
    model that drove is the run's (same fingerprint), the model-free references always."""
    path = run_dir / "drive.json"
    if not path.is_file():
        return {}
    try:
        drive = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}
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


def expected_grid(root: Path) -> list[dict] | None:
    """The union of the sweeps' combinations (None when no launch left a record).

    Hydra keeps one ``multirun.yaml`` per sweep directory, so when several
    presets share a directory (table1, table2 and noise_sweep with
    ``skip_done=true``) only the last launch is there; every job's
    ``.hydra/hydra.yaml`` keeps its own launch's sweeper params, so those are
    read too.
    """
    sources = [(cfg.hydra, cfg) for cfg in map(OmegaConf.load, sorted(root.rglob("multirun.yaml")))]
    seen_launches = set()
    for hydra_file in sorted(root.rglob(".hydra/hydra.yaml")):
        hydra_cfg = OmegaConf.load(hydra_file).hydra
        job_file = hydra_file.with_name("config.yaml")
        if not job_file.is_file():
            continue
        job_cfg = OmegaConf.load(job_file)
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


def unfinished_jobs(root: Path) -> dict:
    """The run directories under ``root`` whose job started (``job.json``, trainers/cluster.py) but
    wrote no ``metrics.json``, keyed like the expected grid; the newest record wins."""
    jobs = {}
    for path in sorted(root.rglob("job.json"), key=lambda p: p.stat().st_mtime):
        if (path.parent / "metrics.json").is_file():
            continue
        try:
            job = json.loads(path.read_text())
            jobs[RunKey.of(job)] = {**job, "_dir": str(path.parent)}
        except (ValueError, KeyError, TypeError):  # a torn or foreign job.json: not a record of ours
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
