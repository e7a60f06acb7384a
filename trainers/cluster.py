"""What a training job leaves about itself for whoever reads the sweep (docs/cluster.md):
``job.json`` in every run directory, written at start and rewritten at the end, names the run's
sweep coordinates, its host and SLURM job, its status and where its logs are, so
``trainers.report`` can list a failed or killed job with its log. The distributed environment
itself (SLURM tasks as DDP ranks, threads per CPU) is a2maml/distributed.py.
"""
from __future__ import annotations

import os
import socket
import time
import traceback
from pathlib import Path


def scheduler_logs() -> dict:
    """Where the scheduler writes this job's stdout and stderr (submitit's files under the sweep
    directory), or {} outside a submitit job."""
    if os.environ.get("SUBMITIT_EXECUTOR") != "slurm":
        return {}
    try:
        import submitit

        paths = submitit.JobEnvironment().paths
        return {"stdout": str(paths.stdout), "stderr": str(paths.stderr)}
    except Exception:  # a record of where logs are must never fail the job itself
        return {}


def job_record(run_dir: Path) -> dict:
    """The facts ``job.json`` holds about the process that trains in ``run_dir``."""
    record = {"host": socket.gethostname(), "pid": os.getpid(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "log": str(Path(run_dir) / "train.log")}
    for key in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID", "SLURM_JOB_PARTITION"):
        if key in os.environ:
            record[key.lower()] = os.environ[key]
    logs = scheduler_logs()
    if logs:
        record["scheduler_log"] = logs
    return record


def failure_record(record: dict, error: BaseException) -> dict:
    """``job.json`` after the job failed: the error's type, message and last frames."""
    return {**record, "status": "failed", "error": f"{type(error).__name__}: {error}",
            "traceback": "".join(traceback.format_exception(type(error), error, error.__traceback__))[-4000:]}
