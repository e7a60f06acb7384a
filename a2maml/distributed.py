"""One process's place in a distributed run, from torchrun's or SLURM's environment
(docs/cluster.md).

Under ``srun -n N python -m trainers.train`` every SLURM task is one DDP rank, as under
``torchrun --nproc_per_node=N``: ``slurm_ddp_env`` translates SLURM's task variables into the
``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT`` that
``torch.distributed`` reads. ``world_size`` is what the run directory's name and the config
fingerprint count (a DDP run is not the one-process run of its config), read the same way, so
it is right even where Hydra names the directory before the training code runs (the submitit
launcher pickles the task function by value: no module-level code of ``trainers.train`` runs in
the job).
"""
from __future__ import annotations

import os
import shutil
import subprocess

DEFAULT_PORT_BASE = 20000  # MASTER_PORT = base + job id mod 10000: two jobs on one node do not collide


def first_host(nodelist: str) -> str:
    """The first host of a SLURM node list (``node[01-04],gpu7`` -> ``node01``): through
    ``scontrol show hostnames`` where it exists, else by reading the simple forms by hand."""
    if shutil.which("scontrol"):
        try:
            out = subprocess.run(["scontrol", "show", "hostnames", nodelist], capture_output=True, text=True,
                                 timeout=10)
            if out.returncode == 0 and out.stdout.split():
                return out.stdout.split()[0]
        except (OSError, subprocess.SubprocessError):
            pass
    head = nodelist.split(",")[0]
    if "[" in head:  # prefix[01-04,07] -> prefix01
        prefix, rest = head.split("[", 1)
        return prefix + rest.split("-")[0].split(",")[0].rstrip("]")
    return head


def slurm_tasks(environ: dict) -> int:
    """The task count of the multi-task SLURM step this process is one task of; 0 where there is
    nothing to translate: not in a SLURM step, one task, or a launcher (torchrun) set WORLD_SIZE."""
    if "WORLD_SIZE" in environ or "SLURM_PROCID" not in environ or "SLURM_STEP_ID" not in environ:
        return 0
    ntasks = int(environ.get("SLURM_STEP_NUM_TASKS", environ.get("SLURM_NTASKS", "1")))
    return ntasks if ntasks > 1 else 0


def slurm_ddp_env(environ: dict) -> dict:
    """The torch.distributed variables for one task of a multi-task SLURM step ({} elsewhere)."""
    ntasks = slurm_tasks(environ)
    if not ntasks:
        return {}
    job = int(environ.get("SLURM_JOB_ID", "0"))
    nodelist = environ.get("SLURM_STEP_NODELIST", environ.get("SLURM_JOB_NODELIST", "localhost"))
    return {
        "WORLD_SIZE": str(ntasks),
        "RANK": environ["SLURM_PROCID"],
        "LOCAL_RANK": environ.get("SLURM_LOCALID", "0"),
        "MASTER_ADDR": environ.get("MASTER_ADDR") or first_host(nodelist),
        "MASTER_PORT": environ.get("MASTER_PORT") or str(DEFAULT_PORT_BASE + job % 10000),
    }


def adopt_slurm_ddp() -> dict:
    """Apply ``slurm_ddp_env`` to this process's environment; returns what it set."""
    env = slurm_ddp_env(dict(os.environ))
    os.environ.update(env)
    return env


def world_size(environ=None) -> int:
    """The number of DDP ranks of this run: torchrun's WORLD_SIZE, else a multi-task SLURM step's
    task count, else 1."""
    environ = os.environ if environ is None else environ
    if "WORLD_SIZE" in environ:
        return int(environ["WORLD_SIZE"])
    return slurm_tasks(dict(environ)) or 1


def cpu_threads(num_threads: int) -> int:
    """torch threads for ``trainer.num_threads``: itself when > 0; 0 = the CPUs SLURM gave the
    task (one thread per CPU, not one per core of a shared node), or torch's default (0) elsewhere."""
    if num_threads > 0:
        return num_threads
    return int(os.environ.get("SLURM_CPUS_PER_TASK", "0") or 0)
