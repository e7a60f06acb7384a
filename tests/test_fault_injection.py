"""Fault injection: a sweep whose result writes fail at random ends, after a rerun with
``skip_done=true``, with the same results as a sweep without faults."""
from __future__ import annotations

import errno
import importlib.util
import os
import random
from pathlib import Path

import pytest

from tests.conftest import TINY, compose_config
from trainers.report.document import report
from trainers.train import run

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("single_agent", "a2maml")
DRIVE = ["eval.drive=true", "eval.drive_trails=2", "eval.drive_frames=12", "eval.controls=[none]"]


def _compare_sweeps():
    spec = importlib.util.spec_from_file_location("compare_sweeps", ROOT / "benchmarks" / "compare_sweeps.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.compare


def _sweep(root: Path, cache: Path, extra=()) -> list[str]:
    """Every method once; the names of the runs that failed."""
    failed = []
    for method in METHODS:
        run_dir = root / method / "overtaking" / "p0.3" / "seed0"
        try:
            run(compose_config([*TINY, f"data.cache_dir={cache}", f"run_dir={run_dir}", f"method={method}",
                                "trainer.epochs=1", *DRIVE, *extra]))
        except OSError as err:
            assert "cannot write" in str(err), err  # the failed write is named, not a raw traceback
            failed.append(method)
    return failed


@pytest.mark.slow
def test_a_sweep_with_failing_writes_reruns_to_the_results_of_a_clean_sweep(tmp_path, data_cache, monkeypatch):
    clean, faulty = tmp_path / "clean", tmp_path / "faulty"
    assert _sweep(clean, data_cache) == []
    draws, real_replace, hit = random.Random(0), os.replace, set()

    def flaky_replace(src, dst):  # a full disk, now and then, at the rename that publishes any file
        name = Path(dst).name
        # every file at random, and the first attempt at each result file for sure
        if draws.random() < 0.2 or (name in ("metrics.json", "drive.json", "controls.json") and name not in hit):
            hit.add(name)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst)

    with monkeypatch.context() as patch:
        patch.setattr(os, "replace", flaky_replace)  # result files, job records and checkpoints alike
        failed = _sweep(faulty, data_cache)
    assert failed and {"metrics.json", "drive.json"} <= hit, (failed, hit)  # faults after training too
    assert not list(faulty.rglob(".*.tmp*")), "a failed write left its temporary file"
    assert _sweep(faulty, data_cache, ["skip_done=true"]) == []
    rows = _compare_sweeps()(clean, faulty)
    assert rows and all(ok for _, ok, _ in rows), rows
    text = report(faulty, tmp_path / "report", qualitative=False).read_text()
    assert "could not be read" not in text and f"{len(METHODS)} finished runs" in text
