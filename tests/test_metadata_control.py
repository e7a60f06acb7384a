"""The metadata control (a2maml/data/metadata_control.py): trees on the non-sensor inputs, and the
report's checks against the stronger of it and the ``blind`` method."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from a2maml import contract as C
from a2maml.data import metadata_control as MC
from a2maml.data.sources import Data
from a2maml.testing import random_batch

SMALL = {"learning_rate": (0.1,), "max_leaf_nodes": (7,), "max_iter": (30, 60)}  # seconds, not minutes


def _split(n: int, seed: int, label) -> torch.Tensor:
    td = random_batch(n, agents=3, height=4, width=4, points=8, seed=seed, clean_copy=False)
    td.set(C.LABEL, label(td, seed).float())
    return td


def _ego_fast(td, seed):
    return td.get(C.SPEED)[:, 0] > 5.0


def _coin(td, seed):
    return torch.rand(td.batch_size[0], generator=torch.Generator().manual_seed(1000 + seed)) > 0.5


def test_the_control_finds_a_label_that_is_the_ego_speed_and_none_in_a_coin_flip():
    found = MC.metadata_control(_split(400, 0, _ego_fast), _split(200, 1, _ego_fast), _split(300, 2, _ego_fast),
                                grid=SMALL, variants=("fleet", "ego"))
    assert found["metadata_fleet_auroc"] > 0.97 and found["metadata_ego_auroc"] > 0.97
    assert found["metadata_ego_max_iter"] in (30.0, 60.0) and found["metadata_control_frames_test"] == 300
    coin = MC.metadata_control(_split(400, 0, _coin), _split(200, 1, _coin), _split(600, 2, _coin), grid=SMALL,
                               variants=("fleet", "ego"))
    for variant in ("fleet", "ego"):
        assert abs(coin[f"metadata_{variant}_auroc"] - 0.5) < 0.1, coin


def test_the_control_reads_no_sensor_and_the_ego_variant_only_the_ego():
    train, test = _split(300, 0, _ego_fast), _split(100, 1, _ego_fast)
    _, model, iterations = MC.fit_variant(train, None, test, "fleet", SMALL)
    before = MC.predict(model, MC.metadata_features(test, "fleet"), iterations)
    perturbed = test.clone()
    g = torch.Generator().manual_seed(5)
    perturbed.set(C.RGB_PIXELS, torch.randint(0, 255, perturbed.get(C.RGB_PIXELS).shape, generator=g,
                                              dtype=torch.uint8))
    perturbed.set(C.LIDAR_POINTS, torch.randn(perturbed.get(C.LIDAR_POINTS).shape, generator=g) * 30)
    perturbed.set(C.LIDAR_MASK, ~perturbed.get(C.LIDAR_MASK))
    perturbed.set(C.LABEL, 1 - perturbed.get(C.LABEL))  # nor the label, nor any diagnostic
    for variant in MC.VARIANTS:
        np.testing.assert_array_equal(MC.metadata_features(test, variant), MC.metadata_features(perturbed, variant))
    np.testing.assert_array_equal(before, MC.predict(model, MC.metadata_features(perturbed, "fleet"), iterations))
    # the ego's variant: slot 0 only; collaborators' values are missing where they are not linked
    moved = test.clone()
    moved.set(C.POSE, torch.cat([moved.get(C.POSE)[:, :1], moved.get(C.POSE)[:, 1:] + 7.0], dim=1))
    np.testing.assert_array_equal(MC.metadata_features(test, "ego"), MC.metadata_features(moved, "ego"))
    assert not np.array_equal(MC.metadata_features(test, "fleet"), MC.metadata_features(moved, "fleet"))
    unlinked = ~(test.get(C.VALID) & test.get(C.IN_RANGE))
    fleet = MC.metadata_features(test, "fleet").reshape(test.batch_size[0], 3, -1)
    assert unlinked[:, 1:].any() and np.isnan(fleet[:, 1:, 0][unlinked[:, 1:].numpy()]).all()
    assert not np.isnan(fleet[:, 0]).any()
    assert MC.metadata_features(test, "fleet_frame").shape[1] == fleet.shape[1] * fleet.shape[2] + 1


def test_a_slot_that_is_never_linked_on_the_train_split_is_no_error():
    train, val, test = (_split(n, seed, _ego_fast) for n, seed in ((200, 0), (60, 1), (60, 2)))
    for td in (train, val):
        valid = td.get(C.VALID).clone()
        valid[:, 2] = False  # the last slot is padding throughout: its columns hold no value
        td.set(C.VALID, valid)
    found = MC.metadata_control(train, val, test, grid=SMALL, variants=("fleet",))
    assert found["metadata_fleet_auroc"] > 0.9


def test_the_control_is_cached_beside_its_dataset_and_reused(tmp_path, monkeypatch):
    data = Data(tmp_path / "overtaking-abc", _split(200, 0, _ego_fast), _split(60, 1, _ego_fast),
                _split(60, 2, _ego_fast))
    data.path.mkdir()
    monkeypatch.setattr(MC, "GRID", SMALL)
    fitted = MC.cached_metadata_control(data, {"mode": "none", "seed": 3})
    path = MC.cache_path(data.path, {"mode": "none"})
    assert path.parent == tmp_path and path.is_file(), "beside the dataset, not inside it"
    assert path == MC.cache_path(data.path, {"mode": "none", "seed": 3}), "no balance: its settings play no part"
    assert path != MC.cache_path(data.path, {"mode": "kinematics", "seed": 0})

    def refit(*args, **kwargs):
        raise AssertionError("the cached control was fitted again")

    monkeypatch.setattr(MC, "metadata_control", refit)
    again = MC.cached_metadata_control(data, None)
    assert again == {k: v for k, v in fitted.items()}
    assert json.loads(path.read_text())["dataset"] == str(data.path)
    path.write_text("{torn")  # a damaged cache is fitted again, not trusted
    with pytest.raises(AssertionError, match="fitted again"):
        MC.cached_metadata_control(data, None)


def _agg():
    from trainers.report.aggregate import aggregate

    meta = {"metadata_fleet_auroc": 0.70, "metadata_ego_auroc": 0.58, "metadata_fleet_frame_auroc": 0.72}

    def runs(method, scenario, auroc, **extra):  # two seeds, AUROC auroc -+ 0.005
        return [{"method": method, "scenario": scenario, "p": 0.3, "seed": seed, "auroc": auroc + d, "adr": 0.5,
                 **extra} for seed, d in ((0, -0.005), (1, 0.005))]

    return aggregate([*runs("blind", "overtaking", 0.60, **meta), *runs("single_agent", "overtaking", 0.66, **meta),
                      *runs("a2maml", "overtaking", 0.73, sensors_none_auroc=0.55, **meta),
                      # runs without the metadata control
                      *runs("blind", "left_turn", 0.62), *runs("single_agent", "left_turn", 0.70),
                      *runs("a2maml", "left_turn", 0.80)])


def test_the_report_checks_against_the_stronger_control():
    from trainers.report.aggregate import clearly_above_blind, strongest_control
    from trainers.report.claims import benchmark_checks
    from trainers.report.headline import strongest_blind
    from trainers.report.tables import controls_table

    agg = _agg()
    assert strongest_control(agg, "overtaking", 0.3) == ("metadata_fleet", (0.70, 0.0))
    assert strongest_control(agg, "left_turn", 0.3)[0] == "blind"
    assert strongest_blind(agg, "overtaking", 0.3) == 0.70
    assert clearly_above_blind(agg, "a2maml", "overtaking", 0.3), "0.73 - 0.70 > its spread, 0.007"
    over, left = benchmark_checks(agg)
    assert "strongest sensor-blind control (metadata trees (fleet)) 0.700 <= 0.70: holds (blind 0.600" in over
    assert "single agent 0.660 >= metadata trees (ego only) + 0.05: holds" in over
    assert "best collaborative (A2MAML) 0.730 >= single + 0.03: holds" in over
    assert ("best collaborative 0.730 >= metadata trees (fleet) + 0.05: **does not hold** (collaboration's result "
            "is within 0.05 AUROC") in over
    assert "blind 0.620 <= 0.70: holds" in left and "single agent 0.700 >= blind + 0.05: holds" in left
    assert "metadata" not in left, "runs without the control are checked as before"
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in controls_table(agg, ["a2maml", "blind"], 0.3)
            if line.startswith("| ")}
    assert rows[("Metadata trees (fleet)", "Overtaking")].endswith("| 0.700 | – | – | – | – | – | – | – | (reference) |")
    assert rows[("Metadata trees (ego only)", "Overtaking")].endswith("| -0.120 |")
    assert rows[("A2MAML", "Overtaking")].endswith("| +0.030 * |")
    assert rows[("Sensor-blind", "Overtaking")].endswith("| -0.100 |")
    assert rows[("Sensor-blind", "Left Turn")].endswith("| (reference) |")
    assert ("Metadata trees (fleet)", "Left Turn") not in rows


def test_gather_reads_the_metadata_control_of_the_run(tmp_path):
    from trainers.report.gather import gather

    for seed, fingerprint in ((0, "f0"), (1, "other")):
        run = tmp_path / f"seed{seed}"
        run.mkdir()
        (run / "metrics.json").write_text(json.dumps({"method": "a2maml", "scenario": "overtaking", "p": 0.3,
                                                      "seed": seed, "auroc": 0.8, "fingerprint": f"f{seed}"}))
        (run / MC.METADATA_FILE).write_text(json.dumps({"fingerprint": fingerprint, "metadata_fleet_auroc": 0.7,
                                                        "metadata_ego_auroc": 0.6, "dataset": "x"}))
    runs = {r["seed"]: r for r in gather(tmp_path)}
    assert runs[0]["metadata_fleet_auroc"] == 0.7 and runs[0]["metadata_ego_auroc"] == 0.6
    assert "metadata_fleet_auroc" not in runs[1], "another config's file is not read"


def test_the_command_adds_the_control_to_finished_runs_without_a_checkpoint(tmp_path, data_cache, monkeypatch,
                                                                              capsys):
    """python -m trainers.metadata_control <runs>: one fit per dataset, metadata_control.json in each
    run of it with the run's fingerprint; a run whose dataset held other frames is skipped."""
    from omegaconf import OmegaConf

    from a2maml.data.sources import load_data
    from a2maml.identity import fingerprint
    from tests.conftest import TINY, compose_config
    from trainers import metadata_control as command
    from trainers.report.gather import gather

    monkeypatch.setattr(MC, "GRID", SMALL)
    cfg = compose_config([*TINY, f"data.cache_dir={data_cache}"])
    stored = load_data(cfg.data, cfg.scenario).stored_frames
    for seed, frames in ((0, stored["train"]), (1, stored["train"]), (2, stored["train"] + 1)):
        run = tmp_path / "runs" / f"seed{seed}"
        run.mkdir(parents=True)
        run_cfg = OmegaConf.merge(cfg, {"seed": seed})
        (run / "config.yaml").write_text(OmegaConf.to_yaml(run_cfg, resolve=True))
        (run / "metrics.json").write_text(json.dumps({
            "method": "a2maml", "scenario": "overtaking", "p": 0.3, "seed": seed, "auroc": 0.8,
            "fingerprint": fingerprint(run_cfg), "frames_stored_train": frames}))
    threads = torch.get_num_threads()
    try:  # trainer.num_threads sets torch's threads for the process: the tests after this one keep theirs
        command.main([str(tmp_path / "runs"), f"data.cache_dir={data_cache}", "trainer.num_threads=1"])
    finally:
        torch.set_num_threads(threads)
    assert "-> 2 of 3 runs" in capsys.readouterr().out
    runs = {r["seed"]: r for r in gather(tmp_path / "runs")}
    assert runs[0]["metadata_fleet_auroc"] == runs[1]["metadata_fleet_auroc"], "one dataset, one control"
    assert "metadata_ego_auroc" in runs[1] and "metadata_fleet_auroc" not in runs[2]
    written = json.loads((tmp_path / "runs" / "seed0" / MC.METADATA_FILE).read_text())
    assert written["fingerprint"] == runs[0]["fingerprint"] and "/" not in written["dataset"]
    with pytest.raises(SystemExit, match="only"):
        command.main([str(tmp_path / "runs"), "method.name=blind"])
