"""The guards of a run directory: one trainer at a time, never over another config's run, atomic files."""
from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import torch

from a2maml.filelock import LockBusy, exclusive_lock
from a2maml.identity import git_commit
from a2maml.results import ResultFileError, read_result, write_atomic

__all__ = ["finished_run", "main_rank", "refuse_foreign_run", "run_dir_lock", "start_afresh", "write_atomic"]

log = logging.getLogger("a2maml")


def main_rank() -> bool:
    """Whether this process is the main one of its job (rank 0 of a DDP job, or alone)."""
    return int(os.environ.get("RANK", "0")) == 0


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
        stored = read_result(path)
    except ResultFileError as err:
        raise ValueError(f"{err} (skip_done: delete it to train this run again)") from err
    if "fingerprint" not in stored:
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


def refuse_foreign_run(run_dir: Path, config_fingerprint: str) -> None:
    """A run directory that holds the run of another config, finished (metrics.json) or not (its
    checkpoints), is never overwritten: two runs differing only in a key the default directory name
    omits (trainer.lr, say) would otherwise silently replace each other's metrics, config and checkpoints."""
    path = run_dir / "metrics.json"
    stored = None
    if path.is_file():
        try:
            stored = read_result(path).get("fingerprint")
        except ResultFileError:
            stored = None
    if stored is not None and stored != config_fingerprint:
        raise ValueError(f"{run_dir} holds a finished run of another config (fingerprint {stored} != "
                         f"{config_fingerprint}); set run_dir=<another directory> (or hydra.run.dir) or delete it")
    for name in ("last.pt", "best.pt"):
        theirs = checkpoint_fingerprint(run_dir / "checkpoints" / name)
        if theirs is not None and theirs != config_fingerprint:
            raise ValueError(f"{run_dir} holds checkpoints/{name} of another config (fingerprint {theirs} != "
                             f"{config_fingerprint}), an unfinished run; resume=true continues only a run of the "
                             f"same config: set run_dir=<another directory> (or hydra.run.dir), or delete "
                             f"{run_dir / 'checkpoints'} to replace that run")


def checkpoint_fingerprint(path: Path) -> str | None:
    """The fingerprint a checkpoint file records (None: no such file, or not a checkpoint of ours)."""
    if not path.is_file():
        return None
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - a torn or foreign file records no fingerprint
        return None
    fp = ckpt.get("fingerprint") if isinstance(ckpt, dict) else None
    return fp if isinstance(fp, str) else None


def start_afresh(run_dir: Path) -> None:
    """Before a run trains from scratch in ``run_dir``: warn about an unfinished run there, and move
    the previous run's logs aside so that the new rows are not appended to them."""
    if (run_dir / "checkpoints" / "last.pt").is_file() and not (run_dir / "metrics.json").is_file():
        log.warning("%s holds an unfinished run (checkpoints/last.pt, no metrics.json); training from scratch. "
                    "Pass resume=true to continue it instead", run_dir)
    # only the main rank writes logs, so only it moves them (a DDP rank 1 would move rank 0's new logs away)
    if main_rank() and (run_dir / "logs").is_dir():
        k = 1 + sum(1 for _ in run_dir.glob("logs.previous-*"))
        os.replace(run_dir / "logs", run_dir / f"logs.previous-{k}")
        log.warning("moved the previous run's logs of %s to logs.previous-%d", run_dir, k)


@contextlib.contextmanager
def run_dir_lock(run_dir: Path):
    """Only one process trains in a run directory at a time: a second one gets a clear error
    instead of writing every log row twice. The main process of a DDP job holds it (ranks > 0
    share the directory by design); a no-op where flock does not exist or is refused."""
    if not main_rank():
        yield
        return
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(exclusive_lock(run_dir / ".run.lock", blocking=False))
        except LockBusy:
            raise ValueError(f"another process is training in {run_dir} right now; wait for it or use another "
                             "run_dir") from None
        yield
