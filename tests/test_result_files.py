"""Result files are written whole or not at all and read defensively; a run directory is data;
the commands refuse bad settings in one line naming the key or file."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from a2maml.identity import fingerprint
from a2maml.metrics import json_metrics
from a2maml.results import ResultFileError, read_result, write_atomic
from tests.conftest import TINY, compose_config

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- writing and reading one file

def test_a_failed_write_leaves_the_previous_file_and_no_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "drive.json"
    write_atomic(path, '{"a": 1}')

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError, match=r"cannot write .*drive\.json"):
        write_atomic(path, '{"a": 2}')
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.json"]


@pytest.mark.parametrize("text, match", [
    ("[1, 2]", "must hold a JSON object"), ('"hello"', "must hold a JSON object"), ("null", "must hold a JSON object"),
    ('{"adr": Infinity}', "not valid JSON.*Infinity"), ('{"adr": NaN}', "not valid JSON.*NaN"),
    ('{"adr": "0.5"}', "key 'adr' must be a number"), ('{"method": 3}', "key 'method' must be text"),
    ('{"controls": "none"}', "key 'controls' must be a list"), ('{"adr": 0.5', "not valid JSON"),
])
def test_a_result_file_of_the_wrong_shape_is_refused_naming_file_and_key(tmp_path, text, match):
    path = tmp_path / "metrics.json"
    path.write_text(text)
    with pytest.raises(ResultFileError, match=match) as err:
        read_result(path)
    assert str(path) in str(err.value)


def test_missing_coordinates_are_named(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text('{"method": "a2maml", "scenario": "overtaking", "p": 0.3, "seed": null}')
    with pytest.raises(ResultFileError, match="key 'seed' must be int"):
        read_result(path, required={"method": str, "scenario": str, "p": float, "seed": int})


def test_a_fifo_or_a_directory_named_like_a_result_file_is_refused_without_opening(tmp_path):
    fifo = tmp_path / "metrics.json"
    os.mkfifo(fifo)
    with pytest.raises(ResultFileError, match="not a regular file"):
        read_result(fifo)  # opening a FIFO would block until a writer comes
    (tmp_path / "d" / "metrics.json").mkdir(parents=True)
    with pytest.raises(ResultFileError, match="a directory"):
        read_result(tmp_path / "d" / "metrics.json")


def test_every_published_result_file_reads_back():
    """The checks refuse nothing the project writes: every result file under docs/results reads."""
    names = ("metrics.json", "drive.json", "controls.json")
    files = [p for p in (ROOT / "docs" / "results").rglob("*.json") if p.name in names]
    assert files
    for p in files:
        read_result(p)


# ---------------------------------------------------------------- the report and a bad run

def _metrics(method, seed, adr):
    return {"method": method, "scenario": "overtaking", "p": 0.3, "seed": seed, "adr": adr, "auroc": 0.5 + adr / 4,
            "eir": 0.1, "ece": 0.05, "f1": adr, "package_size_kib": 0.5, "fingerprint": f"{method}{seed}",
            "commit": "abc", "note": "synthetic"}


def _drive(method, seed):
    return {"fingerprint": f"{method}{seed}", "model_collision_rate": 0.1 * seed, "model_success_rate": 0.8,
            "model_progress": 0.9, "expert_collision_rate": 0.0, "expert_progress": 1.0, "frames": 20,
            "model_threshold_rule": "val_rate", "method": method, "scenario": "overtaking", "p": 0.3, "seed": seed}


def _synthetic_sweep(root: Path) -> list[Path]:
    """Two methods x three seeds of result files, as trainers.train and trainers.drive write them."""
    files = []
    for method in ("a2maml", "single_agent"):
        for seed in range(3):
            d = root / method / "overtaking" / "p0.3" / f"seed{seed}"
            d.mkdir(parents=True)
            write_atomic(d / "metrics.json", json_metrics(_metrics(method, seed, 0.4 + 0.1 * seed)))
            write_atomic(d / "drive.json", json_metrics(_drive(method, seed)))
            write_atomic(d / "controls.json", json_metrics({"fingerprint": f"{method}{seed}", "sensors_none_auroc": 0.5,
                                                            "controls": ["none"]}))
            files += [d / "metrics.json", d / "drive.json", d / "controls.json"]
    return files


def _comparable(runs, root):
    return sorted(json.dumps({**r, "_dir": str(Path(r["_dir"]).relative_to(root))}, sort_keys=True, default=str)
                  for r in runs)


def test_a_torn_metrics_json_is_listed_in_the_report_and_the_other_runs_are_reported(tmp_path):
    from trainers.report.document import report

    files = _synthetic_sweep(tmp_path)
    torn = files[3]
    torn.write_text(torn.read_text()[:40])
    (files[7].parent / "drive.json").write_text("[1]")
    text = report(tmp_path, qualitative=False).read_text()
    assert "5 finished runs" in text
    assert "## Missing or failed: result files that could not be read (2)" in text
    assert f"`{torn}`" in text and "not valid JSON" in text
    assert f"`{files[7].parent / 'drive.json'}`" in text and "must hold a JSON object" in text


# JSON values: anything (an object lacks the coordinates, so a metrics.json holding one is bad too)
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True)
                     | st.text(max_size=5), lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c,
                                                                                              max_size=3), max_leaves=6)
_damage = st.one_of(st.tuples(st.just("value"), _json), st.tuples(st.just("truncate"), st.floats(0, 0.999)))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damage=st.dictionaries(st.integers(0, 17), _damage, min_size=1, max_size=4))
def test_any_damaged_result_files_are_listed_and_the_good_runs_reported_unchanged(tmp_path_factory, damage):
    """Arbitrary JSON values and byte truncations written into a sweep's result files: the report
    finishes, lists every damaged file by path, and reports the other runs exactly as a sweep
    without those files."""
    from trainers.report.document import report
    from trainers.report.gather import gather

    root, clean = tmp_path_factory.mktemp("sweep"), tmp_path_factory.mktemp("clean")
    files = _synthetic_sweep(root)
    _synthetic_sweep(clean)
    bad = []
    for index, (kind, arg) in damage.items():
        path = files[index]
        if kind == "value":
            text = json.dumps(arg)  # Python's json writes NaN / Infinity as a careless writer would
            if path.name != "metrics.json" and isinstance(arg, dict) and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < float("inf")
                    or v is None for v in arg.values()):
                text = "{" + text  # an object of numbers is a fine drive or controls file: tear it instead
        else:
            text = path.read_text()[:int(arg * len(path.read_text()))]
        path.write_text(text)
        bad.append(path)
        (clean / path.relative_to(root)).unlink()
    text = report(root, qualitative=False).read_text()
    for path in bad:
        assert f"`{path}`" in text, path
    problems = []
    assert _comparable(gather(root, problems), root) == _comparable(gather(clean), clean)
    assert sorted(p for p, _ in problems) == sorted(bad)


def test_a_torn_multirun_yaml_is_listed_not_a_traceback(tmp_path):
    from trainers.report.document import report

    _synthetic_sweep(tmp_path)
    (tmp_path / "multirun.yaml").write_text("hydra: {sweeper: [")
    text = report(tmp_path, qualitative=False).read_text()
    assert f"`{tmp_path / 'multirun.yaml'}`:" in text and "cannot be read as a Hydra record" in text


# ---------------------------------------------------------------- drive.json, controls.json, the reference cache

@pytest.fixture
def config_only_run(tmp_path, data_cache):
    """A run directory holding the resolved config.yaml a finished tiny run has (no training)."""
    cfg = compose_config([*TINY, f"data.cache_dir={data_cache}"])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    return run, cfg


def _with_checkpoint(run, cfg, **extra):
    from trainers.experiment import build_model, num_agents_of

    model = build_model(cfg)
    (run / "checkpoints").mkdir(exist_ok=True)
    torch.save({"model": model.state_dict(), "fingerprint": fingerprint(cfg), "epoch": 1,
                "num_agents": num_agents_of(cfg), **extra}, run / "checkpoints" / "last.pt")


def test_torn_drive_json_is_named_and_rerun(config_only_run, caplog):
    from trainers.drive import drive_run

    run, _ = config_only_run
    (run / "drive.json").write_text('{"expert_progress": 1.0, "never_br')  # a write that failed half way
    result = drive_run(run, "never_brake", trails=1, frames=12)
    assert any(str(run / "drive.json") in r.getMessage() and "driven again" in r.getMessage() for r in caplog.records)
    assert read_result(run / "drive.json")["never_brake_trails"] == 1 == result["never_brake_trails"]


def test_a_damaged_reference_cache_entry_is_driven_again_with_a_warning(tmp_path, caplog):
    from a2maml.closed_loop.references import _digest, reference_logs
    from a2maml.sim import SimConfig

    sim = SimConfig(episode_length=12)
    sim.camera.height = sim.camera.width = 12
    first = reference_logs("overtaking", sim, [5], "expert", tmp_path)
    (path,) = (tmp_path / "drive").glob("*.json")
    stored = json.loads(path.read_text())
    assert stored["digest"] == _digest(stored["rows"])
    cases = [  # (the edit, with its checksum refreshed or not, the reason named)
        (lambda r: r.update(collided=True), True, "expert collided"),
        (lambda r: r.update(distance=7889785.5), True, "distance"),
        (lambda r: r.update(distance="abc"), True, "not a finite number"),
        (lambda r: r.update(distance=0.0), False, "checksum"),
    ]
    for edit, refresh, reason in cases:
        rows = json.loads(json.dumps(stored["rows"]))
        edit(rows[0])
        path.write_text(json.dumps({"rows": rows, "digest": _digest(rows) if refresh else stored["digest"]}))
        caplog.clear()
        again = reference_logs("overtaking", sim, [5], "expert", tmp_path)
        assert again == first
        assert any(reason in r.getMessage() and str(path) in r.getMessage() for r in caplog.records), reason
        assert json.loads(path.read_text()) == stored  # replaced by the drive


def test_a_run_config_with_an_interpolation_is_refused_naming_the_key(config_only_run, monkeypatch):
    from trainers.experiment import RunConfigError, run_config

    run, _ = config_only_run
    text = (run / "config.yaml").read_text()
    monkeypatch.setenv("SECRET_TOKEN", "hunter2")
    (run / "config.yaml").write_text(text.replace("cache_dir: ", "cache_dir: ${oc.env:SECRET_TOKEN}", 1))
    with pytest.raises(RunConfigError, match=r"key data.cache_dir holds an interpolation") as err:
        run_config(run)
    assert "hunter2" not in str(err.value)
    assert not any("hunter2" in p.name for p in run.parent.rglob("*"))


def test_a_recorded_cache_dir_that_does_not_exist_decides_no_path(config_only_run, tmp_path):
    from trainers.experiment import RunConfigError, run_config

    run, _ = config_only_run
    cfg = OmegaConf.load(run / "config.yaml")
    cfg.data.cache_dir = str(tmp_path / "elsewhere")
    OmegaConf.save(cfg, run / "config.yaml")
    with pytest.raises(RunConfigError, match="data.cache_dir=.*does not exist here; pass data.cache_dir"):
        run_config(run)
    assert not (tmp_path / "elsewhere").exists()
    assert run_config(run, [f"data.cache_dir={tmp_path}"]).data.cache_dir == str(tmp_path)


def test_unfinished_checkpoints_of_another_config_are_never_overwritten(tmp_path):
    from trainers.run_dir import refuse_foreign_run

    (tmp_path / "checkpoints").mkdir()
    torch.save({"fingerprint": "0123456789abcdef", "model": {}}, tmp_path / "checkpoints" / "last.pt")
    with pytest.raises(ValueError, match="0123456789abcdef != fedcba9876543210.*set run_dir=") as err:
        refuse_foreign_run(tmp_path, "fedcba9876543210")
    assert "resume=true continues only a run of the same config" in str(err.value)
    refuse_foreign_run(tmp_path, "0123456789abcdef")  # its own config: a fresh start or a resume may go on


def test_the_trim_copy_of_a_split_is_checked_against_the_free_space(tmp_path, monkeypatch):
    from tensordict import TensorDict

    from a2maml.data import storage
    from a2maml.data.storage import DatasetError, SplitWriter

    writer = SplitWriter(tmp_path / "train", TensorDict({"x": torch.zeros(1000)}, batch_size=[]), 4)
    writer.write(TensorDict({"x": torch.ones(2, 1000)}, batch_size=[2]))
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(storage.shutil, "disk_usage", lambda p: usage._replace(free=100))
    with pytest.raises(DatasetError, match="trimming the split to its 2 frames copies"):
        writer.close(trim=True)


def test_the_local_slurm_script_stops_only_what_it_started(tmp_path):
    script = (ROOT / "benchmarks" / "cluster" / "slurm_local.sh").read_text()
    assert "pkill" not in script and "killall" not in script
    assert 'stop_pid munged "$STATE/munged.pid"' in script
    body = script[script.index("foreign() {"):script.index("start_munge() {")]
    mine = subprocess.Popen(["sleep", "60"])
    other = subprocess.Popen(["sleep", "61"])
    try:
        (tmp_path / "sleep.pid").write_text(str(mine.pid))
        out = subprocess.run(["bash", "-c", 'set -euo pipefail; die() { echo "DIE: $*"; exit 3; }\n'
                              'pid_alive() { [[ -f "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null; }\n' + body
                              + f'\nforeign sleep {tmp_path / "sleep.pid"}; echo; refuse_foreign sleep '
                              f'{tmp_path / "sleep.pid"}'], capture_output=True, text=True, timeout=30)
        first = out.stdout.splitlines()[0].split()
        assert str(other.pid) in first and str(mine.pid) not in first
        assert out.returncode == 3 and "this script did not start is running" in out.stdout
    finally:
        mine.kill()
        other.kill()


# ---------------------------------------------------------------- one line in the project's terms

def _cli(module: str, *args) -> subprocess.CompletedProcess:
    import sys

    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                          timeout=300, env={**os.environ, "A2MAML_CACHE": os.environ.get("A2MAML_CACHE", "/tmp")})


def _one_line(out: subprocess.CompletedProcess, *words) -> None:
    assert out.returncode != 0
    assert "Traceback" not in out.stderr, out.stderr[-2000:]
    for w in words:
        assert w in out.stderr, (w, out.stderr[-2000:])


@pytest.mark.parametrize("override, words", [
    ("eval.controls=[bogus]", ("eval.controls", "bogus")),
    ("eval.pose_errors=[-1]", ("eval.pose_errors",)),
    ("eval.budget_ranks=[bogus]", ("eval.budget_ranks",)),
    ("trainer.device=gpu0", ("trainer.device", "gpu0")),
    ("bogus.key=1", ("bogus.key", "is not a key")),
    ("trainer.lr=0.5", ("trainer.lr=0.5", "changes what the run trained")),
])
def test_a_bad_setting_of_evaluate_is_one_line_naming_the_key(config_only_run, override, words):
    run, cfg = config_only_run
    _with_checkpoint(run, cfg)
    _one_line(_cli("trainers.evaluate", f"run={run}", override), "a2maml-evaluate:", *words)


@pytest.mark.parametrize("override, words", [
    ("corruption.p=1.5", ("corruption.p must be in [0, 1], got 1.5",)),  # refused as the experiment builds it
    ("trainer.epochs=0", ("trainer.epochs must be an integer >= 1",)),
    ("eval.controls=[bogus]", ("eval.controls", "bogus")),  # an evaluation setting, refused before training
])
def test_a_bad_setting_of_the_main_job_is_one_line_naming_the_key(tmp_path, override, words):
    import sys

    out = subprocess.run([sys.executable, "-m", "trainers.train", override, f"data.cache_dir={tmp_path / 'cache'}"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    _one_line(out, "a2maml-train:", *words)
    assert not (tmp_path / "cache").exists(), "refused before any data was generated"


def test_bad_drive_arguments_and_checkpoints_are_one_line(config_only_run, tmp_path):
    run, cfg = config_only_run
    _one_line(_cli("trainers.drive", f"run={run}", "frames=0", "policy=expert"), "frames must be an integer >= 2")
    (tmp_path / "file").write_text("")
    _one_line(_cli("trainers.drive", f"run={tmp_path / 'file'}"), "is a file, not a directory")
    _one_line(_cli("trainers.drive", f"run={run}", f"out={tmp_path / 'file'}", "policy=expert"), "out=", "is a file")
    (run / "checkpoints").mkdir()
    torch.save([1, 2, 3], run / "checkpoints" / "last.pt")
    _one_line(_cli("trainers.drive", f"run={run}"), "is not a checkpoint of this project")
    torch.save({"fingerprint": fingerprint(cfg)}, run / "checkpoints" / "last.pt")
    _one_line(_cli("trainers.drive", f"run={run}"), "holds no model weights")
    (run / "config.yaml").write_text("")
    _one_line(_cli("trainers.drive", f"run={run}"), "is not a run's config")


def test_paired_names_a_damaged_metrics_json_and_checks_out_before_scoring(tmp_path, caplog):
    from trainers.paired import finished_runs, main

    _synthetic_sweep(tmp_path)
    torn = tmp_path / "a2maml" / "overtaking" / "p0.3" / "seed0" / "metrics.json"
    torn.write_text('{"method": "a2')
    assert len(finished_runs(tmp_path, "a2maml")) == 2
    assert any(str(torn) in r.getMessage() for r in caplog.records)
    with pytest.raises(SystemExit, match="its directory .*missing does not exist"):
        main([f"sweep={tmp_path}", "a=a2maml", "b=single_agent", "resamples=20", f"out={tmp_path / 'missing' / 'x.json'}"])


def test_settings_no_run_can_train_with_are_refused_naming_the_key():
    from trainers.checks import check_run_config

    with pytest.raises(ValueError, match="trainer.lr must be a finite number, got inf"):
        check_run_config(compose_config(["trainer.lr=inf"]))
    with pytest.raises(ValueError, match="method.hazard_map_weight=.*pass method.hazard_map_weight=0"):
        check_run_config(compose_config(["data=autocast", "data.path=/nonexistent"]))


def test_a_float64_pose_or_points_is_refused_where_it_enters():
    from a2maml import contract as C
    from a2maml.methods.base import validate_batch
    from a2maml.testing import random_batch

    for key in (C.POSE, ("agents", "lidar", "points")):
        td = random_batch(batch=2, height=12, width=12, points=16)
        td.set(key, td.get(key).double())
        with pytest.raises(ValueError, match=r"got torch.float64 .*cast it to float32"):
            validate_batch(td, ["rgb", "lidar"])


def test_a_meta_json_split_of_the_wrong_shape_is_a_dataset_error(tmp_path):
    from a2maml.data.storage import FORMAT_VERSION, DatasetError, open_dataset

    (tmp_path / "meta.json").write_text(json.dumps({"format": FORMAT_VERSION, "complete": True,
                                                    "splits": {"train": "x"}}))
    with pytest.raises(DatasetError, match="splits.train must be an object"):
        open_dataset(tmp_path)


# ---------------------------------------------------------------- guarantees of the protocol

def test_training_validation_and_test_draw_separate_corruption_streams(tiny_cfg, monkeypatch):
    """Training epoch e corrupts with stream 1 + e, validation with its own, the test split with 0: every
    split's frame index starts at 0, so a training epoch on stream 0 would see the test frames' faults."""
    import sys

    from a2maml.data.corruption import SensorCorruption
    from a2maml.evaluation import TEST_STREAM, VAL_STREAM
    from trainers.train import run

    calls = []
    forward = SensorCorruption.forward

    def recording(self, td, stream=0):
        frame = sys._getframe(1)
        while "torch" in frame.f_code.co_filename:  # nn.Module's call machinery
            frame = frame.f_back
        calls.append((frame.f_code.co_name, stream))
        return forward(self, td, stream)

    monkeypatch.setattr(SensorCorruption, "forward", recording)
    cfg = tiny_cfg.copy()
    cfg.eval.controls, cfg.eval.budgets, cfg.eval.pose_errors = [], [], []
    run(cfg)
    streams = {s for _, s in calls}
    training = {s for caller, s in calls if caller == "train_epoch"}
    assert training == {1 + e for e in range(int(cfg.trainer.epochs))}
    assert TEST_STREAM == 0 and {TEST_STREAM, VAL_STREAM} <= streams
    assert not training & {TEST_STREAM, VAL_STREAM}


def test_the_rate_matched_threshold_comes_from_validation_when_it_has_both_classes():
    from a2maml.evaluation import matched_metrics

    class Scored:
        frames = 10

        def __init__(self, threshold):
            self.threshold = threshold

        def rate_matched_threshold(self):
            return self.threshold

        def at_threshold(self, t):
            return {"adr": t, "f1": t}

    out = matched_metrics(Scored(0.3), Scored(0.9))
    assert out["matched_threshold"] == 0.3 and out["matched_adr"] == 0.3


def test_a_reference_cache_path_that_is_a_directory_is_named_before_driving(tmp_path, monkeypatch):
    from a2maml.closed_loop import references
    from a2maml.sim import SimConfig

    sim = SimConfig(episode_length=12)
    sim.camera.height = sim.camera.width = 12
    references.reference_logs("overtaking", sim, [5], "expert", tmp_path)
    (path,) = (tmp_path / "drive").glob("*.json")
    path.unlink()
    path.mkdir()
    monkeypatch.setattr(references, "drive", lambda *a: pytest.fail("drove although the result cannot be stored"))
    with pytest.raises(OSError, match=f"drive reference cache {path} is a directory; remove it"):
        references.reference_logs("overtaking", sim, [5], "expert", tmp_path)
