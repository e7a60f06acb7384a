"""Hardening: no code runs from a dataset, no NaN is scored, one faulty message
cannot poison a batch."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.data.generate import ensure_dataset
from a2maml.data.storage import DatasetError, _file_digests, _file_sizes, open_dataset
from a2maml.metrics import EvalMetrics
from a2maml.sim import SimConfig
from a2maml.testing import random_batch
from tests.conftest import build


class Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _dataset_with_a_non_tensor(tmp_path, value):
    """A tiny dataset whose train split also holds ``note = value``, sizes and checksums in
    meta.json refreshed as a careful attacker would."""
    sim = SimConfig(episode_length=6)
    sim.camera.height = sim.camera.width = 12
    path, _ = ensure_dataset(tmp_path / "cache", "overtaking", sim, {"train": 1, "test": 1}, seed=0, progress=False)
    split = path / "train"
    td = TensorDict.load_memmap(str(split)).to_tensordict()
    td.set_non_tensor("note", value)
    shutil.rmtree(split)
    td.memmap(str(split))
    meta = json.loads((path / "meta.json").read_text())
    meta["splits"]["train"]["files"] = _file_sizes(split)
    meta["splits"]["train"]["digests"] = _file_digests(split)
    (path / "meta.json").write_text(json.dumps(meta))
    return path


def test_a_pickle_in_a_dataset_directory_is_refused_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    path = _dataset_with_a_non_tensor(tmp_path, Payload(marker))
    with pytest.raises(DatasetError, match="cannot load"):
        open_dataset(path)
    assert not marker.exists()


def test_non_finite_logits_are_an_error_not_a_score():
    td = random_batch(batch=8)
    td["label"] = torch.tensor([1.0, 1, 1, 1, 0, 0, 0, 0])
    td["logit"] = torch.full((8,), float("nan"))
    metrics = EvalMetrics(["rgb", "lidar"])
    with pytest.raises(ValueError, match="non-finite logit"):
        metrics.update(td, torch.zeros(8, 4), torch.ones(8, 4))


@pytest.mark.parametrize("method", ["v2x_vit", "v2vnet", "blind", "a2maml", "who2com"])
def test_a_faulty_message_drops_that_link_only(method):
    """NaN/Inf in one collaborator's pose, speed or delay (even a padded slot's) drops that
    link for that frame: the logits equal those of the same batch with the link cut."""
    model = build(method).eval()
    td = random_batch(batch=6, height=24, width=24, points=128)
    td[C.IN_RANGE][:, 1] = True
    td[C.VALID][:, 1] = True
    broken = td.clone()
    broken[C.SPEED][:3, 1] = float("inf")
    broken[C.POSE][3:, 1, 0] = float("nan")
    cut = td.clone()
    cut[C.IN_RANGE][:, 1] = False
    cut[C.SPEED][:3, 1] = 0.0
    cut[C.POSE][3:, 1, 0] = 0.0
    with torch.no_grad():
        got, want = model(broken)["logit"], model(cut)["logit"]
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want)
    assert not broken[C.IN_RANGE][:, 1].any()  # the dropped link is visible to package accounting


def test_a_non_finite_ego_speed_is_an_input_error():
    model = build("v2x_vit").eval()
    td = random_batch(batch=4, height=24, width=24, points=128)
    td[C.SPEED][1, 0] = float("nan")
    with pytest.raises(ValueError, match="ego"):
        model(td)


@pytest.mark.parametrize("override,match", [
    ("trainer.batch_size=-4", "trainer.batch_size"), ("trainer.batch_size=0", "trainer.batch_size"),
    ("trainer.epochs=0", "trainer.epochs"), ("trainer.lr=0", "trainer.lr"),
    ("data.val_trails=-1", "data.val_trails"),
    ("trainer.compile=true trainer.compile_backend=nope", "trainer.compile_backend"),
    ("data.balance.mode=bogus", "data.balance.mode"), ("data.balance.speed_bin=0", "data.balance.speed_bin"),
    ("corruption.p=1.5", "corruption.p"), ("eval.controls=[bogus]", "eval.controls"),
    ("eval.heldout=true eval.heldout_val=[nope]", "eval.heldout_val"), ("eval.pose_errors=[-1]", "eval.pose_errors"),
])
def test_run_settings_that_cannot_train_are_refused_before_anything_runs(tmp_path, override, match):
    from tests.conftest import TINY, compose_config
    from trainers.checks import SettingError
    from trainers.train import run

    cfg = compose_config([*TINY, f"data.cache_dir={tmp_path / 'cache'}", *override.split()])
    with pytest.raises(SettingError, match=match):
        run(cfg, run_dir=tmp_path / "run")
    assert not (tmp_path / "cache").exists()  # refused before the data was generated


def test_a_finished_run_of_another_config_is_never_overwritten(tmp_path):
    from a2maml.identity import fingerprint
    from trainers.run_dir import refuse_foreign_run
    from tests.conftest import TINY, compose_config

    cfg = compose_config(TINY)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.json").write_text(json.dumps({"fingerprint": fingerprint(cfg), "adr": 0.5}))
    refuse_foreign_run(run_dir, fingerprint(cfg))  # the same config: rerunning is fine
    other = compose_config([*TINY, "trainer.lr=0.01"])
    with pytest.raises(ValueError, match="another config"):
        refuse_foreign_run(run_dir, fingerprint(other))


def test_staging_left_by_a_killed_writer_is_removed(tmp_path):
    from a2maml.data.storage import DatasetDir

    target = DatasetDir(tmp_path / "overtaking-abc")
    dead = tmp_path / "overtaking-abc.partial-999999999"  # no such pid
    alive = tmp_path / f"overtaking-abc.partial-{os.getppid()}"
    other = tmp_path / "left_turn-abc.partial-999999999"
    for d in (dead, alive, other):
        (d / "train").mkdir(parents=True)
    staging = target.begin()
    assert staging.is_dir() and not dead.exists() and alive.exists() and other.exists()


def test_a_truncated_metrics_json_is_named_not_a_traceback(tmp_path):
    from trainers.run_dir import finished_run

    (tmp_path / "metrics.json").write_text('{"adr": 0.5')
    with pytest.raises(ValueError, match="metrics.json is not valid JSON"):
        finished_run(tmp_path, "abc")


def test_a_second_process_in_the_same_run_dir_is_refused(tmp_path):
    import fcntl

    from trainers.run_dir import run_dir_lock

    with run_dir_lock(tmp_path):
        with open(tmp_path / ".run.lock", "w") as other:  # what a second process would try
            with pytest.raises(BlockingIOError):
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ValueError, match="another process is training"):
            with run_dir_lock(tmp_path):  # flock is per open file: a second open conflicts like a process
                pass
    with run_dir_lock(tmp_path):  # released afterwards
        pass


@pytest.mark.parametrize("field,value", [("noise_std", [0.3]), ("noise_std", [0.6, 0.25]), ("blur_length", [0, 0]),
                                         ("drop_fraction", [0.5, 1.5]), ("drop_fraction", [0.2, 0.4, 0.6])])
def test_corruption_ranges_are_checked(field, value):
    from a2maml.data.corruption import CorruptionConfig, SensorCorruption

    with pytest.raises(ValueError, match=f"corruption.{field}"):
        SensorCorruption(CorruptionConfig(**{field: value}))
    SensorCorruption(CorruptionConfig())  # the defaults pass


def test_a_split_that_cannot_fit_on_the_disk_is_refused_before_writing(tmp_path, monkeypatch):
    import collections

    from a2maml.data import storage

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(storage.shutil, "disk_usage", lambda p: usage(10**6, 10**6 - 1000, 1000))
    frame = random_batch(batch=1)[0]
    with pytest.raises(DatasetError, match="MiB free"):
        storage.SplitWriter(tmp_path / "train", frame, 100)
    assert not (tmp_path / "train").exists()


@pytest.mark.parametrize("change,match", [
    (lambda td: td.set(C.RGB_PIXELS, td.get(C.RGB_PIXELS).float()), "pixels.*uint8"),
    (lambda td: td.set(C.RGB_PIXELS, td.get(C.RGB_PIXELS)[:, :, :1].contiguous()), "3 colour channels"),
    (lambda td: td.set(C.LIDAR_MASK, td.get(C.LIDAR_MASK).float()), "mask.*bool"),
    (lambda td: td.set(C.VALID, td.get(C.VALID).float()), "valid.*bool"),
    (lambda td: td.set(C.POSE, td.get(C.POSE)[..., :2].contiguous()), "pose"),
    (lambda td: td.set(C.SPEED, td.get(C.SPEED).long()), r"speed.*: expected a floating dtype with"),
    (lambda td: td.get(C.AGENTS).del_("pose"), "lacks.*pose"),
])
def test_off_contract_batches_fail_with_the_key_named(change, match):
    model = build("a2maml").eval()
    td = random_batch(batch=3, height=24, width=24, points=64)
    change(td)
    with pytest.raises(ValueError, match=match):
        model(td)


def test_best_checkpoint_is_chosen_on_validation_when_there_is_one(tiny_cfg, monkeypatch):
    """best.pt follows the validation F1, never the test split's, and the reported val metrics
    are the final model's (evaluated once, reused): the matched-rate metrics too take no pass of
    their own over either split."""
    import trainers.trainer as T
    from trainers.train import run

    calls = []
    real = T.score_method

    def spy(method, td, corruption, device, stream=T.TEST_STREAM, batch_size=256, amp=False, control=None,
            threshold=0.5):
        calls.append("val" if stream == T.VAL_STREAM else ("test" if control is None else "control"))
        return real(method, td, corruption, device, stream, batch_size, amp, control, threshold)

    monkeypatch.setattr(T, "score_method", spy)
    tiny_cfg.trainer.eval_every = 1
    result = run(tiny_cfg)
    epochs = tiny_cfg.trainer.epochs
    assert calls.count("val") == epochs  # one per evaluated epoch, none extra at the end
    assert calls.count("test") == epochs
    assert "matched_adr" in result and 0.0 < result["matched_threshold"] < 1.0
    last = torch.load(Path(tiny_cfg.run_dir) / "checkpoints" / "last.pt", weights_only=True)
    best = torch.load(Path(tiny_cfg.run_dir) / "checkpoints" / "best.pt", weights_only=True)
    history = json.loads(last["history"])
    val_f1 = [rec["val"]["f1"] for rec in history]
    test_f1 = [rec["eval"]["f1"] for rec in history]
    assert best["best"] == max(val_f1) and best["epoch"] == 1 + val_f1.index(max(val_f1))
    assert result["val_f1"] == val_f1[-1] and result["f1"] == test_f1[-1]


METHODS = ["a2maml", "single_agent", "v2vnet", "who2com", "when2com", "v2x_vit", "blind"]
_BAD = [float("nan"), float("inf"), float("-inf"), 1e30, -1e30, 0.0, 1e-30]


@pytest.mark.parametrize("method", METHODS)
def test_fuzz_bad_values_in_any_input_key_give_finite_logits_or_a_clear_error(method):
    """Property-based (hypothesis): NaN, Inf, huge, tiny and zero values written into random
    slots of any float input key (poses, speeds, delays, LiDAR points) and an empty LiDAR mask
    give finite logits, or a ValueError that names the problem; never a NaN."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    model = build(method).eval()
    keys = [C.POSE, C.SPEED, C.DELAY, C.LIDAR_POINTS]

    @settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(key=st.sampled_from(keys), value=st.sampled_from(_BAD),
           slots=st.lists(st.integers(0, 3), min_size=1, max_size=4, unique=True),
           frames=st.lists(st.integers(0, 2), min_size=1, max_size=3, unique=True), empty_mask=st.booleans())
    def check(key, value, slots, frames, empty_mask):
        td = random_batch(batch=3, height=16, width=16, points=32)
        td.set(C.DELAY, torch.zeros(3, 4))
        v = td.get(key).clone()
        idx = torch.tensor(frames)[:, None], torch.tensor(slots)[None, :]
        v[idx] = value
        td.set(key, v)
        if empty_mask:
            td.set(C.LIDAR_MASK, torch.zeros_like(td.get(C.LIDAR_MASK)))
        try:
            with torch.no_grad():
                logit = model(td)["logit"]
        except ValueError as err:
            assert "ego" in str(err) and 0 in slots  # only the ego's own broken metadata may refuse
            return
        assert torch.isfinite(logit).all(), (key, value, slots, frames)

    check()


def test_a_same_size_overwrite_of_a_data_file_is_detected(tmp_path):
    """meta.json holds a checksum per file: labels overwritten with 7.0, same size."""
    sim = SimConfig(episode_length=6)
    sim.camera.height = sim.camera.width = 12
    path, _ = ensure_dataset(tmp_path / "cache", "overtaking", sim, {"train": 1, "test": 1}, seed=0, progress=False)
    open_dataset(path)  # intact: opens
    label = path / "train" / "label.memmap"
    size = label.stat().st_size
    label.write_bytes(torch.full((size // 4,), 7.0).numpy().tobytes())
    with pytest.raises(DatasetError, match="label.memmap"):
        open_dataset(path)
    open_dataset(path, verify="sizes")  # the fast mode checks sizes only
    with pytest.raises(ValueError, match="verify"):
        open_dataset(path, verify="nothing")


def test_a_dataset_with_a_non_tensor_entry_is_refused(tmp_path):
    path = _dataset_with_a_non_tensor(tmp_path, "a plain string, no pickle")
    with pytest.raises(DatasetError, match="non-tensor|cannot load"):
        open_dataset(path)


def test_a_fresh_start_in_a_used_run_dir_does_not_append_to_the_old_logs(tiny_cfg):
    from trainers.train import run

    tiny_cfg.trainer.epochs = 1
    run(tiny_cfg)
    run_dir = Path(tiny_cfg.run_dir)
    old = sorted(p.relative_to(run_dir / "logs") for p in (run_dir / "logs").rglob("*") if p.is_file())
    assert any(r.suffix == ".csv" for r in old)
    (run_dir / "metrics.json").unlink()  # as if the first run had crashed before finishing
    run(tiny_cfg)
    assert (run_dir / "logs.previous-1").is_dir()
    for rel in old:  # every log file of the new run starts afresh: no file holds two runs' rows
        if rel.suffix == ".csv":
            new_rows = (run_dir / "logs" / rel).read_text().splitlines()
            old_rows = (run_dir / "logs.previous-1" / rel).read_text().splitlines()
            assert len(new_rows) == len(old_rows)


def test_meta_json_of_the_wrong_shape_is_a_dataset_error(tmp_path):
    (tmp_path / "meta.json").write_text("[1, 2]")
    with pytest.raises(DatasetError, match="JSON object"):
        open_dataset(tmp_path)


def test_a_checkpoint_that_cannot_be_written_names_the_path_and_leaves_no_temp_file(tmp_path, monkeypatch):
    import trainers.checkpoint as T

    handles = []

    def full_disk(obj, f):
        f.write(b"partial")
        handles.append(f)
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 266112 vs 266016")

    real_usage = T.shutil.disk_usage

    def usage(path):  # the free space is measured once the partial file is closed and removed
        assert handles[0].closed and not (tmp_path / "last.pt.tmp").exists()
        return real_usage(path)

    monkeypatch.setattr(T.torch, "save", full_disk)
    monkeypatch.setattr(T.shutil, "disk_usage", usage)
    (tmp_path / "last.pt").write_bytes(b"previous")
    with pytest.raises(OSError, match="cannot write checkpoint .*last.pt.*MiB free"):
        T.atomic_save({"x": 1}, tmp_path / "last.pt")
    assert (tmp_path / "last.pt").read_bytes() == b"previous" and not (tmp_path / "last.pt.tmp").exists()


def test_a_run_whose_checkpoint_cannot_be_written_ends_with_that_error_and_job_json_failed(tiny_cfg, tmp_path,
                                                                                            monkeypatch):
    """A full disk at a checkpoint: the error shown last is the checkpoint's (path, free space), job.json
    says failed with it, and no temporary file is left in the run directory."""
    import trainers.checkpoint as T
    from trainers.train import run

    real_save = T.torch.save

    def full_at_best(obj, f):
        if Path(f.name).name.startswith("best"):
            raise RuntimeError("unexpected pos 1087488 vs 1087376")
        real_save(obj, f)

    monkeypatch.setattr(T.torch, "save", full_at_best)
    with pytest.raises(OSError, match="cannot write checkpoint .*best.pt"):
        run(tiny_cfg, Path(tiny_cfg.run_dir))
    run_dir = Path(tiny_cfg.run_dir)
    job = json.loads((run_dir / "job.json").read_text())
    assert job["status"] == "failed" and "best.pt" in job["error"]
    assert not [p for p in run_dir.rglob("*") if ".tmp" in p.name]


def test_a_one_frame_trail_is_refused_with_its_reason():
    with pytest.raises(ValueError, match="episode_length.*>= 2"):
        SimConfig(episode_length=1).validate()


def test_an_unknown_method_is_refused_with_the_registered_names():
    from types import SimpleNamespace

    from a2maml.methods import METHODS, build_method

    with pytest.raises(ValueError, match=r"unknown method 'a2mam'; registered: \['a2maml', "):
        build_method(SimpleNamespace(name="a2mam"), None, 4)
    assert "a2maml" in METHODS


@pytest.mark.parametrize("args", [["--p", "0.5"], ["--seed", "7"], ["--p", "nan"]])
def test_filmstrip_matching_no_run_names_the_seeds_and_ps_that_kept_checkpoints(tmp_path, args):
    """A filter that matches nothing says which seeds and p the runs with checkpoints have (it said
    'no run kept its checkpoints/last.pt', although they did)."""
    from trainers.filmstrip import main

    d = tmp_path / "a2maml" / "overtaking" / "p0.3" / "seed0"
    (d / "checkpoints").mkdir(parents=True)
    (d / "checkpoints" / "last.pt").write_bytes(b"")
    (d / "metrics.json").write_text(json.dumps({"method": "a2maml", "scenario": "overtaking", "p": 0.3, "seed": 0,
                                                "auroc": 0.8, "adr": 0.6, "fingerprint": "f"}))
    with pytest.raises(SystemExit, match=r"no run with .*runs that kept checkpoints/last.pt have seeds \[0\] and p \[0.3\]"):
        main([str(tmp_path), *args])
