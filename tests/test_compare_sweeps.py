"""benchmarks/compare_sweeps.py: the check behind every "no behaviour change" claim."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "compare_sweeps.py"


def _sweep(root: Path, auroc: float, collision: float, seconds: float, overrides: str = "loop=dagger") -> Path:
    run = root / "a2maml" / "overtaking" / "p0.3" / "seed0" / overrides
    run.mkdir(parents=True)
    (run / "metrics.json").write_text(json.dumps({"auroc": auroc, "adr": None, "seconds_fit": seconds,
                                                  "wall_seconds": seconds, "commit": str(seconds)}))
    (run / "drive.json").write_text(json.dumps({"model_collision_rate": collision, "fingerprint": str(seconds)}))
    return root


def _compare(a: Path, b: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), str(a), str(b)], capture_output=True, text=True)


def test_equal_up_to_timings_commit_and_undefined_values(tmp_path):
    out = _compare(_sweep(tmp_path / "a", 0.8, 0.1, 1.0), _sweep(tmp_path / "b", 0.8, 0.1, 2.0))
    assert out.returncode == 0, out.stdout
    assert "metrics.json | 2/2 values equal" in out.stdout and "drive.json | 1/1 values equal" in out.stdout


def test_a_changed_metric_or_drive_value_or_a_missing_run_fails(tmp_path):
    before = _sweep(tmp_path / "a", 0.8, 0.1, 1.0)
    for name, (auroc, collision) in {"metric": (0.81, 0.1), "drive": (0.8, 0.2)}.items():
        out = _compare(before, _sweep(tmp_path / name, auroc, collision, 1.0))
        assert out.returncode == 1 and "values equal;" in out.stdout, (name, out.stdout)
    (tmp_path / "empty").mkdir()
    out = _compare(before, tmp_path / "empty")
    assert out.returncode == 1 and "missing after" in out.stdout


def test_a_new_metric_is_listed_and_a_vanished_one_fails(tmp_path):
    before = _sweep(tmp_path / "a", 0.8, 0.1, 1.0)
    after = _sweep(tmp_path / "b", 0.8, 0.1, 1.0)
    path = next(after.rglob("metrics.json"))
    path.write_text(path.read_text().replace('"auroc"', '"new_metric": 1.0, "auroc"'))
    out = _compare(before, after)
    assert out.returncode == 0 and "1 new keys (new_metric" in out.stdout, out.stdout
    path.write_text(path.read_text().replace('"auroc": 0.8, ', ''))
    assert _compare(before, after).returncode == 1


def test_a_run_directory_named_with_the_old_separators_finds_its_renamed_twin(tmp_path):
    """Run directories once joined their overrides as key=value,key=value, now key-value+key-value."""
    before = _sweep(tmp_path / "a", 0.8, 0.1, 1.0, "loop=dagger,trainer.epochs=3")
    out = _compare(before, _sweep(tmp_path / "b", 0.8, 0.1, 2.0, "loop-dagger+trainer.epochs-3"))
    assert out.returncode == 0 and "metrics.json | 2/2 values equal" in out.stdout, out.stdout
