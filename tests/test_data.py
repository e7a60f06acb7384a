"""Dataset pipeline: determinism, config-keyed cache, damage detection, occlusion, loading."""
from __future__ import annotations

import json

import pytest
import torch

from a2maml import contract as C
from a2maml.data.generate import dataset_dir, ensure_dataset
from a2maml.data.stats import occlusion_stats
from a2maml.data.storage import DatasetError, iterate_batches, open_dataset
from a2maml.sim import SimConfig

SMALL = dict(episode_length=12)
TRAILS = {"train": 2, "test": 2}


def _sim(**kw):
    cfg = SimConfig(**{**SMALL, **kw})
    cfg.camera.height = cfg.camera.width = 24
    return cfg


def test_same_seed_and_config_give_identical_datasets(tmp_path):
    _, a = ensure_dataset(tmp_path / "a", "left_turn", _sim(), TRAILS, seed=1, progress=False)
    _, b = ensure_dataset(tmp_path / "b", "left_turn", _sim(), TRAILS, seed=1, progress=False)
    for split in TRAILS:
        assert (a[split] == b[split]).all()
    _, c = ensure_dataset(tmp_path / "c", "left_turn", _sim(), TRAILS, seed=2, progress=False)
    assert not torch.equal(a["train"][C.RGB_PIXELS], c["train"][C.RGB_PIXELS])


def test_frames_follow_the_contract(tmp_path):
    _, splits = ensure_dataset(tmp_path, "overtaking", _sim(), TRAILS, seed=0, progress=False)
    td = splits["train"]
    n = 2 * SMALL["episode_length"]
    assert td.batch_size == (n,) and td[C.AGENTS].batch_size == (n, 4)
    expected = {C.RGB_PIXELS: torch.uint8, C.LIDAR_POINTS: torch.float32, C.LIDAR_MASK: torch.bool,
                C.VALID: torch.bool, C.IN_RANGE: torch.bool, C.POSE: torch.float32, C.LABEL: torch.float32,
                C.INDEX: torch.int64, C.TRAIL_ID: torch.int64, C.FRAME_ID: torch.int64,
                C.hazard_visible_key("rgb"): torch.bool, C.available_key("lidar"): torch.bool}
    for key, dtype in expected.items():
        assert td[key].dtype == dtype, key
    assert torch.equal(td[C.INDEX], torch.arange(n))
    assert td[C.VALID][:, 0].all() and (td[C.POSE][:, 0] == 0).all()
    assert torch.equal(td[C.FRAME_ID][: SMALL["episode_length"]], torch.arange(SMALL["episode_length"]))
    # train and test never share a trail: their first frames differ
    assert not torch.equal(td[C.RGB_PIXELS][0], splits["test"][C.RGB_PIXELS][0])


def test_validation_split_holds_its_own_trails_and_leaves_the_others_unchanged(tmp_path):
    _, plain = ensure_dataset(tmp_path / "a", "left_turn", _sim(), TRAILS, seed=0, progress=False)
    _, with_val = ensure_dataset(tmp_path / "b", "left_turn", _sim(), {**TRAILS, "val": 1}, seed=0, progress=False)
    for split in TRAILS:  # each trail's seed depends on its split, not on which other splits exist
        assert (plain[split] == with_val[split]).all()
    val = with_val["val"]
    assert val.batch_size == (SMALL["episode_length"],)
    for split in TRAILS:
        assert not torch.equal(val[C.RGB_PIXELS][0], plain[split][C.RGB_PIXELS][0])


def test_cache_is_reused_and_keyed_by_config(tmp_path):
    path, _ = ensure_dataset(tmp_path, "red_light", _sim(), TRAILS, seed=0, progress=False)
    stamp = (path / "meta.json").stat().st_mtime_ns
    again, _ = ensure_dataset(tmp_path, "red_light", _sim(), TRAILS, seed=0, progress=False)
    assert again == path and (path / "meta.json").stat().st_mtime_ns == stamp
    other = dataset_dir(tmp_path, "red_light", _sim(num_background=2), TRAILS, 0)
    assert other != path
    meta = json.loads((path / "meta.json").read_text())
    assert meta["complete"] and meta["splits"]["train"]["frames"] == 24 and "brake_fraction" in meta["splits"]["test"]


def test_damaged_partial_and_foreign_datasets_are_refused(tmp_path):
    path, _ = ensure_dataset(tmp_path, "overtaking", _sim(), TRAILS, seed=0, progress=False)
    victim = next((path / "train").rglob("*.memmap"))
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="damaged"):
        open_dataset(path)
    victim.write_bytes(data)
    open_dataset(path)
    with pytest.raises(DatasetError, match="another config"):
        open_dataset(path, expected_hash="0" * 12)
    meta = json.loads((path / "meta.json").read_text())
    (path / "meta.json").write_text(json.dumps({**meta, "complete": False}))
    with pytest.raises(DatasetError, match="incomplete"):
        open_dataset(path)
    (path / "meta.json").unlink()
    with pytest.raises(DatasetError, match="partial or damaged"):
        open_dataset(path)
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")


def test_explicit_data_path_made_with_another_config_is_refused(tmp_path):
    from a2maml.data.sources import load_data
    from tests.conftest import TINY, compose_config

    cfg = compose_config([*TINY, f"data.cache_dir={tmp_path}"])
    data = load_data(cfg.data, cfg.scenario)
    other = compose_config([*TINY, f"data.path={data.path}", "scenario.sim.num_background=1"])
    with pytest.raises(DatasetError, match="another config"):
        load_data(other.data, other.scenario)
    with pytest.raises(TypeError, match=r"load_data\(cfg.data, cfg.scenario\)"):
        load_data(cfg)  # the root config: the loader takes its own sections
    with pytest.raises(ValueError, match="scenario section"):
        load_data(cfg.data)


@pytest.mark.parametrize("bad,match", [
    (dict(scenario="highway"), "scenario"),
    (dict(max_collaborators=-1), "collaborators"),
    (dict(max_collaborators=40), "collaborators"),
])
def test_impossible_requests_fail_clearly(tmp_path, bad, match):
    bad = dict(bad)  # the parameter object is shared by reruns (mutmut runs each test twice): never mutate it
    scenario = bad.pop("scenario", "overtaking")
    with pytest.raises(ValueError, match=match):
        ensure_dataset(tmp_path, scenario, _sim(**bad), TRAILS, seed=0, progress=False)


@pytest.mark.parametrize("scenario", ["overtaking", "left_turn", "red_light"])
def test_occlusion_only_collaborators_see_the_hazard(tmp_path, scenario):
    """On the test split, >= 30% of brake frames have the hazard seen by collaborators only."""
    _, splits = ensure_dataset(tmp_path, scenario, SimConfig(), {"train": 1, "test": 16}, seed=0, progress=False)
    stats = occlusion_stats(splits["test"])
    assert stats["brake_frames"] > 20
    assert stats["only_collaborators_see"] >= 0.30, stats


def test_batches_cover_the_split_and_shard_disjointly(tmp_path):
    _, splits = ensure_dataset(tmp_path, "overtaking", _sim(), TRAILS, seed=0, progress=False)
    td = splits["train"]
    g = torch.Generator().manual_seed(0)
    seen = torch.cat([b[C.INDEX] for b in iterate_batches(td, 5, shuffle=True, generator=g)])
    assert sorted(seen.tolist()) == list(range(td.batch_size[0]))
    g0, g1 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    r0 = torch.cat([b[C.INDEX] for b in iterate_batches(td, 4, True, g0, shard=(0, 2))])
    r1 = torch.cat([b[C.INDEX] for b in iterate_batches(td, 4, True, g1, shard=(1, 2))])
    assert not set(r0.tolist()) & set(r1.tolist()) and len(r0) == len(r1)


def test_concurrent_workers_generate_one_dataset(tmp_path, monkeypatch):
    """Two sweep workers asking for the same missing dataset: one generates, the other waits and reads it."""
    import threading

    from a2maml.data import generate as G

    calls = []
    real = G.generate_dataset
    monkeypatch.setattr(G, "generate_dataset", lambda *a, **k: calls.append(1) or real(*a, **k))
    results, errors = [], []

    def worker():
        try:
            results.append(G.ensure_dataset(tmp_path, "left_turn", _sim(), TRAILS, seed=0, progress=False)[1])
        except Exception as e:  # noqa: BLE001 - surfaced below
            errors.append(e)

    threads = [threading.Thread(target=worker) for _ in range(2)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors and len(calls) == 1 and len(results) == 2
    assert (results[0]["train"] == results[1]["train"]).all()


def test_file_systems_without_flock_still_generate(tmp_path, monkeypatch):
    import fcntl

    def refuse(*_):
        raise OSError(38, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", refuse)
    with pytest.warns(UserWarning, match="cannot lock"):
        path, splits = ensure_dataset(tmp_path, "overtaking", _sim(), TRAILS, seed=0, progress=False)
    assert path.is_dir() and splits["train"].batch_size[0] > 0


def test_onset_stats_counts_trails_that_start_mid_brake():
    from tensordict import TensorDict

    from a2maml.data.stats import onset_stats

    # trail 0 brakes from its first frame, trail 1 later, trail 2 never
    td = TensorDict({C.TRAIL_ID: torch.tensor([0, 0, 0, 1, 1, 1, 2, 2]),
                     C.FRAME_ID: torch.tensor([0, 1, 2, 0, 1, 2, 0, 1]),
                     C.LABEL: torch.tensor([1., 1., 0., 0., 1., 1., 0., 0.])}, batch_size=[8])
    assert onset_stats(td) == {"trails_with_brakes": 2, "braking_from_first_frame": 1,
                               "share_braking_from_first_frame": 0.5}


@pytest.mark.parametrize("knows", ["fleet", "all"])
def test_a_trail_that_ends_in_a_collision_keeps_its_frames(tmp_path, monkeypatch, knows):
    """A collision ends a trail early: its frames before the crash are kept (variable-length
    trails, the split trimmed to what was written) and counted; only an omniscient expert
    crashing while it drives is a bug."""
    import a2maml.data.generate as G

    real, calls = G.rollout_trail, []

    def crash_first(env, seed, steps, policy):
        calls.append(seed)
        ro, collided = real(env, seed, steps, policy)
        return (ro[: steps // 2], True) if len(calls) == 1 else (ro, collided)

    monkeypatch.setattr(G, "rollout_trail", crash_first)
    sim = _sim(expert_knows=knows)
    sim.behaviour.expert_share = 1.0  # the expert drives: its crash is checked
    if knows == "all":
        with pytest.raises(RuntimeError, match="omniscient expert collided"):
            ensure_dataset(tmp_path, "red_light", sim, TRAILS, seed=0, progress=False)
        return
    path, splits = ensure_dataset(tmp_path, "red_light", sim, TRAILS, seed=0, progress=False)
    meta = json.loads((path / "meta.json").read_text())
    assert meta["splits"]["train"]["expert_collisions"] == meta["splits"]["train"]["collisions"] == 1
    assert meta["splits"]["test"]["collisions"] == 0
    n = SMALL["episode_length"]
    train = splits["train"]
    assert train.batch_size[0] == n // 2 + n == meta["splits"]["train"]["frames"]
    assert torch.equal(train[C.INDEX], torch.arange(train.batch_size[0]))
    assert torch.equal(train[C.TRAIL_ID], torch.tensor([0] * (n // 2) + [1] * n))
    assert len(set(calls)) == sum(TRAILS.values())  # no seed skipped or drawn twice


def test_behaviour_policy_drives_the_recorded_trails(tmp_path):
    """With the random policy driving every trail the ego's speed ignores the expert; with the
    expert driving it brakes exactly when labelled (speed falls after a brake label)."""
    def ego_speeds(share):
        sim = _sim(episode_length=30)
        sim.behaviour.expert_share = share
        _, splits = ensure_dataset(tmp_path / str(share), "overtaking", sim, {"train": 4, "test": 1}, seed=3,
                                   progress=False)
        td = splits["train"]
        return td[C.SPEED][:, 0], td[C.LABEL], td[C.TRAIL_ID]

    for share in (0.0, 1.0):
        speed, label, trail = ego_speeds(share)
        same = trail[1:] == trail[:-1]
        braked = ((speed[1:] < speed[:-1]) | ((speed[1:] == 0) & (speed[:-1] == 0)))[same]
        followed = (braked == (label[:-1][same] > 0.5)).float().mean()
        if share == 1.0:
            assert followed == 1.0
        else:
            assert followed < 0.9 and 0 < braked.float().mean() < 0.6


def test_record_every_keeps_every_kth_frame_of_the_same_trails(tmp_path):
    """record_every=k stores frames 0, k, 2k, ... of the very trails record_every=1 stores."""
    _, full = ensure_dataset(tmp_path / "a", "left_turn", _sim(), TRAILS, seed=0, progress=False)
    _, every3 = ensure_dataset(tmp_path / "b", "left_turn", _sim(record_every=3), TRAILS, seed=0, progress=False)
    a, b = full["train"], every3["train"]
    keep = (a[C.FRAME_ID] % 3) == 0
    assert b.batch_size[0] == int(keep.sum())
    for key in (C.RGB_PIXELS, C.LIDAR_POINTS, C.LABEL, C.POSE, C.FRAME_ID, C.TRAIL_ID):
        assert torch.equal(a[key][keep], b[key]), key
    assert torch.equal(b[C.INDEX], torch.arange(b.batch_size[0]))
    with pytest.raises(ValueError, match="record_every"):
        _sim(record_every=0).validate()


def test_simulator_code_hash_reads_the_generating_modules_only(monkeypatch):
    """The dataset name changes with every module that makes frames (the simulator, the scenarios,
    this generator, the env that rolls the trails out), not with the analysis script labelstats or
    the drawing module viz: editing those keeps the cached data."""
    from pathlib import Path

    from a2maml.data import generate

    read = []
    original = Path.read_text
    monkeypatch.setattr(Path, "read_text", lambda self: read.append(self.name) or original(self))
    generate.simulator_code_hash()
    assert {"simulator.py", "raycast.py", "behaviour.py", "env.py", "generate.py"} <= set(read)
    assert not {"labelstats.py", "viz.py"} & set(read)


def test_two_dataset_directories_hold_the_same_frames_only_when_every_digest_matches(tmp_path):
    import shutil

    from a2maml.data.storage import same_frames
    path, _ = ensure_dataset(tmp_path / "a", "overtaking", _sim(), TRAILS, seed=0, progress=False)
    renamed = tmp_path / "renamed"
    shutil.copytree(path, renamed)  # the same frames under another cache name
    meta = json.loads((renamed / "meta.json").read_text())
    (renamed / "meta.json").write_text(json.dumps({**meta, "config_hash": "f" * 12}))
    assert same_frames(path, renamed)
    other, _ = ensure_dataset(tmp_path / "b", "overtaking", _sim(), TRAILS, seed=1, progress=False)
    assert not same_frames(path, other)
    assert not same_frames(path, tmp_path / "nowhere")
    del meta["splits"]["train"]["digests"]  # written before digests: nothing to compare, not the same
    (renamed / "meta.json").write_text(json.dumps(meta))
    assert not same_frames(path, renamed)
