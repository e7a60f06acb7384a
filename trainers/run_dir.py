"""The guards of a run directory: one trainer at a time, never over another config's run, atomic files."""
from __future__ import annotations

import contextlib
import json
import logging
import os
from pathlib import Path

from a2maml.filelock import LockBusy, exclusive_lock
from a2maml.identity import git_commit
from a2maml.metrics import read_metrics

log = logging.getLogger("a2maml")


def main_rank() -> bool:
    """Whether this process is the main one of its job (rank 0 of a DDP job, or alone)."""
    return int(os.environ.get("RANK", "0")) == 0


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename: a kill leaves the old file or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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


def refuse_foreign_run(run_dir: Path, config_fingerprint: str) -> None:
    """A run directory that holds the finished run of another config is never overwritten: two runs
    differing only in a key the default directory name omits (trainer.lr, say) would otherwise
    silently replace each other's metrics, config and checkpoints."""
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
