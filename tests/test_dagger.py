"""DAgger-style aggregation (a2maml/closed_loop/dagger.py): recorded frames, the training hook, resume, errors."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from a2maml import contract as C
from a2maml.data.generate import ensure_dataset, trail_seed
from a2maml.data.storage import DatasetError
from a2maml.sim import SimConfig
from a2maml.sim.behaviour import BehaviourConfig
from tests.conftest import TINY, compose_config
from a2maml.closed_loop.driver import drive
from trainers.checks import check_run_config
from trainers.train import run

SMALL = dict(episode_length=30, camera=dict(height=24, width=24), lidar=dict(channels=8, azimuth_steps=32))


def small_sim(**kw) -> SimConfig:
    from a2maml.config import typed

    return typed({**SMALL, **kw}, SimConfig)


def test_recorded_frames_are_the_generated_frames_when_the_expert_drives(tmp_path):
    """Frames recorded while driving carry exactly what the data generator stores for the same
    trail: the same keys, dtypes, sensors and labels (so they can join a training split)."""
    sim = small_sim(behaviour=dataclasses.asdict(BehaviourConfig(expert_share=1.0)))
    trails = {"train": 2, "test": 1, "val": 1}
    _, splits = ensure_dataset(tmp_path, "left_turn", sim, trails, seed=3, progress=False)
    stored = splits["train"]
    # the generator seeds TorchRL's env with the trail seed, and its rollout's reset then draws the
    # trail it plays from the env's generator: replay those trails
    from a2maml.data.generate import make_torchrl_env

    env = make_torchrl_env("left_turn", sim)
    seeds = []
    for k in range(2):
        env.set_seed(trail_seed(3, "train", k))
        env.reset()
        seeds.append(int(env._env.unwrapped.sim.seed))
    record = []
    drive("left_turn", sim, seeds, "expert", record=record)
    frames = torch.cat(record)
    assert set(frames.keys(True, True)) == set(stored.keys(True, True))
    for k in range(2):
        got = frames[frames.get(C.TRAIL_ID) == k]
        want = stored[stored.get(C.TRAIL_ID) == k]
        got = got[got.get(C.FRAME_ID).argsort()]
        n = got.batch_size[0]
        assert n >= 20 and torch.equal(want.get(C.FRAME_ID)[:n], got.get(C.FRAME_ID))
        for key in stored.keys(True, True):
            if key == C.INDEX:  # the corruption key: the generator's running index, the driver's (trail, frame)
                continue
            a, b = want.get(key)[:n], got.get(key)
            assert a.dtype == b.dtype and torch.equal(a, b), key


def test_record_every_and_the_labels_follow_the_expert():
    sim = small_sim()
    seeds = [trail_seed(0, "dagger", k) for k in range(4)]
    record = []
    logs = drive("overtaking", sim, seeds, "never_brake", record=record, record_every=4)
    frames = torch.cat(record)
    assert bool((frames.get(C.FRAME_ID) % 4 == 0).all())
    assert frames.batch_size[0] == sum(-(-log.frames // 4) for log in logs)
    # every frame: the label is the expert's decision in the state the driver reached, whatever it did
    record = []
    logs = drive("overtaking", sim, seeds, "never_brake", record=record)
    frames = torch.cat(record)
    brakes = [int(frames.get(C.LABEL)[frames.get(C.TRAIL_ID) == k].sum()) for k in range(len(seeds))]
    assert brakes == [log.frames - log.expert_go_frames for log in logs] and sum(brakes) > 0
    assert frames.batch_size[0] == sum(log.frames for log in logs)


def _cfg(tmp_path, data_cache, *extra, name="run"):
    return compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / name}", "eval.controls=[]",
                           "method=single_agent", "trainer.dagger_frames=16", *extra])


def test_dagger_adds_driven_frames_and_a_resumed_run_reads_them(tmp_path, data_cache):
    import a2maml.closed_loop.dagger as G

    extra = ["trainer.epochs=4", "trainer.dagger_rounds=1"]  # one round, before epoch ceil(4 / 2) = 2
    straight = run(_cfg(tmp_path, data_cache, *extra, name="straight"))
    plain = run(_cfg(tmp_path, data_cache, "trainer.epochs=4", "trainer.dagger_rounds=0", name="plain"))
    assert straight["dagger_frames"] > 0 and plain["dagger_frames"] == 0
    assert straight["dagger_rounds_run"] == 1 and plain["dagger_rounds_run"] == 0
    assert straight["fingerprint"] != plain["fingerprint"]
    meta = json.loads((tmp_path / "straight" / "dagger" / "round0" / "meta.json").read_text())
    assert meta["dagger"]["frames"] == straight["dagger_frames"] and meta["dagger"]["epoch"] == 2
    # the round's driving is a phase of fit in the time profile; without rounds it is 0
    assert 0 < straight["seconds_dagger"] < straight["seconds_fit"] and plain["seconds_dagger"] == 0.0
    a = torch.load(tmp_path / "straight" / "checkpoints" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "plain" / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert any(not torch.equal(a[k], b[k]) for k in a), "the driven frames changed nothing"

    class Crash(RuntimeError):
        pass

    def crash_after_the_round(trainer):  # after epoch 2, the first trained on the driven frames (of 4)
        if trainer.epoch == 3:
            raise Crash("simulated kill")

    with pytest.raises(Crash):
        run(_cfg(tmp_path, data_cache, *extra, name="crashed"), trainer_hooks={"post_epoch": [crash_after_the_round]})
    # resumed after the round: the stored frames are read, nothing is driven again
    real_drive = G.drive
    G.drive = lambda *a, **k: (_ for _ in ()).throw(AssertionError("drove again"))
    try:
        resumed = run(_cfg(tmp_path, data_cache, *extra, "resume=true", name="crashed"))
    finally:
        G.drive = real_drive
    assert resumed["dagger_frames"] == straight["dagger_frames"]
    for key in ("adr", "auroc", "ece"):
        assert resumed[key] == pytest.approx(straight[key], abs=0, nan_ok=True), key
    c = torch.load(tmp_path / "crashed" / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], c[k]) for k in a)


def test_resume_without_the_driven_frames_is_refused(tmp_path, data_cache):
    import shutil

    extra = ["trainer.epochs=4", "trainer.dagger_rounds=1"]  # the round before epoch 2

    def crash(trainer):
        if trainer.epoch == 3:
            raise RuntimeError("simulated kill")

    with pytest.raises(RuntimeError, match="simulated kill"):
        run(_cfg(tmp_path, data_cache, *extra), trainer_hooks={"post_epoch": [crash]})
    shutil.rmtree(tmp_path / "run" / "dagger" / "round0")
    with pytest.raises(DatasetError, match="resumed after DAgger round 0"):
        run(_cfg(tmp_path, data_cache, *extra, "resume=true"))


def test_the_main_job_trains_open_loop_and_the_driving_experiments_use_dagger():
    """loop=open (the default) neither aggregates nor drives; loop=dagger, which the three paper
    experiments select, does both; a run's results do not depend on how the values were set."""
    from a2maml.identity import fingerprint

    main = compose_config([])
    assert main.trainer.dagger_rounds == 0 and not main.eval.drive
    dagger = compose_config(["loop=dagger"])
    assert dagger.trainer.dagger_rounds == 3 and dagger.trainer.dagger_trails == 64 and dagger.eval.drive
    for experiment in ("table1", "table2", "noise_sweep"):
        cfg = compose_config([f"+experiment={experiment}", "method=a2maml", "scenario=left_turn", "seed=1"])
        assert cfg.trainer.dagger_rounds == 3 and cfg.eval.drive, experiment
    by_hand = compose_config(["trainer.dagger_rounds=3", "trainer.dagger_trails=64", "eval.drive=true"])
    assert fingerprint(by_hand) == fingerprint(dagger)
    assert fingerprint(main) != fingerprint(dagger)


@pytest.mark.parametrize("rounds, epochs, at", [
    (3, 4, [1, 2, 3]), (3, 200, [50, 100, 150]), (1, 3, [2]), (3, 2, [1]), (2, 1, []), (0, 10, []), (1, 2, [1]),
])
def test_rounds_are_spread_over_training(rounds, epochs, at):
    from a2maml.closed_loop.dagger import dagger_epochs

    assert dagger_epochs(rounds, epochs) == at


@pytest.mark.parametrize("override, message", [
    ("trainer.dagger_rounds=-1", "trainer.dagger_rounds must be >= 0"),
    ("trainer.dagger_trails=0", "trainer.dagger_trails must be >= 1"),
    ("trainer.dagger_threshold=often", "trainer.dagger_threshold must be a probability in"),
    ("trainer.dagger_threshold=1.5", "trainer.dagger_threshold must be a probability in"),
    ("eval.drive_threshold=never", "eval.drive_threshold must be a probability in"),
])
def test_dagger_settings_are_checked_before_training(tmp_path, data_cache, override, message):
    with pytest.raises(ValueError, match=message):
        check_run_config(_cfg(tmp_path, data_cache, "trainer.epochs=2", override))


def test_dagger_needs_a_validation_split_and_is_skipped_on_recorded_data(tmp_path, data_cache, caplog):
    with pytest.raises(ValueError, match="dagger_threshold=val_rate needs a validation split"):
        check_run_config(_cfg(tmp_path, data_cache, "data.val_trails=0"))
    check_run_config(_cfg(tmp_path, data_cache, "data.val_trails=0", "trainer.dagger_threshold=0.5"))
    check_run_config(_cfg(tmp_path, data_cache, "data.val_trails=0", "trainer.dagger_rounds=0"))
    # recorded data cannot be driven: the rounds are not applied (tests/test_autocast.py), not refused
    check_run_config(compose_config(["data=autocast", "data.path=/nonexistent", "trainer.dagger_rounds=3",
                                     "method.hazard_map_weight=0"]))


def test_frames_of_another_layout_are_refused():
    from a2maml.testing import random_batch
    from a2maml.closed_loop.dagger import append_frames

    train = random_batch(4)
    other = train.exclude(C.ZONE_DISTANCE) if C.ZONE_DISTANCE in train.keys() else train.exclude(C.LABEL)
    with pytest.raises(ValueError, match="do not match the training split's layout"):
        append_frames(train, other)
    assert append_frames(train, train.clone()).batch_size[0] == 8
