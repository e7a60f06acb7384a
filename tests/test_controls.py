"""Sensor-blind controls: the three test-time transforms, the ``blind`` method, their
metrics in every run, the standalone evaluation of a finished run, and the report's table."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.data.controls import (CONTROL_PREFIX, CONTROLS, ShuffleMeta, check_controls, make_control, meta_donors,
                                  sensors_ego, sensors_none, shuffle_meta)
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from tests.conftest import TINY, build, compose_config

SENSOR_KEYS = (C.RGB_PIXELS, C.LIDAR_POINTS, C.LIDAR_MASK)
KEPT_KEYS = (C.RGB_AVAILABLE, C.LIDAR_AVAILABLE, C.VALID, C.IN_RANGE, C.POSE, C.SPEED)


def frames(b: int = 6, a: int = 3, seed: int = 0) -> TensorDict:
    """Hand-made frames: every sensor non-zero where available, one padded and one out-of-range slot."""
    g = torch.Generator().manual_seed(seed)
    valid = torch.ones(b, a, dtype=torch.bool)
    valid[0, 2] = False  # frame 0: slot 2 is padding
    in_range = valid.clone()
    in_range[1, 1] = False  # frame 1: slot 1 out of range
    rgb_avail = valid.clone()
    rgb_avail[2, 1] = False  # frame 2: collaborator 1 has no camera
    group = {
        "valid": valid, "in_range": in_range,
        "pose": torch.randn(b, a, 3, generator=g) * 20, "speed": torch.rand(b, a, generator=g) * 10 + 1,
        "rgb": {"pixels": (torch.randint(1, 256, (b, a, 3, 4, 4), generator=g, dtype=torch.uint8)
                           * rgb_avail[..., None, None, None]), "available": rgb_avail},
        "lidar": {"points": torch.randn(b, a, 8, 3, generator=g) + 5.0, "mask": valid[..., None].expand(b, a, 8).clone(),
                  "available": valid.clone()},
    }
    group["pose"][:, 0] = 0.0
    group["lidar"]["points"] *= group["lidar"]["mask"][..., None]  # the contract: zeros where masked
    return TensorDict({C.AGENTS: TensorDict(group, batch_size=[b, a]), C.INDEX: torch.arange(b),
                       C.LABEL: torch.zeros(b)}, batch_size=[b])


# ---------------------------------------------------------------- the transforms
def test_sensors_none_blacks_out_every_sensor_and_keeps_everything_else():
    td = frames()
    out = sensors_none(td.clone())
    assert (out[C.RGB_PIXELS] == 0).all() and (out[C.LIDAR_POINTS] == 0).all() and not out[C.LIDAR_MASK].any()
    for key in KEPT_KEYS:
        assert torch.equal(out[key], td[key]), key
    for m in C.MODALITIES:  # flagged as blackout where the sensor exists (diagnostics only)
        have = td[C.available_key(m)] & td[C.VALID]
        assert torch.equal(out[C.corrupted_key(m)], have)
        assert (out[C.corruption_type_key(m)][have] == (2 if m == "rgb" else 1)).all()
        assert (out[C.corruption_type_key(m)][~have] == -1).all()


def test_sensors_ego_keeps_the_ego_exactly_and_blacks_out_every_collaborator():
    td = frames()
    out = sensors_ego(td.clone())
    for key in SENSOR_KEYS:
        assert torch.equal(out[key][:, 0], td[key][:, 0]), key
        assert (out[key][:, 1:] == 0).all(), key
    for key in KEPT_KEYS:
        assert torch.equal(out[key], td[key]), key
    assert not out[C.corrupted_key("lidar")][:, 0].any() and out[C.corrupted_key("lidar")][:, 1:].any()


def test_blackout_is_the_corruption_stages_blackout():
    td = frames()
    corrupt = SensorCorruption(CorruptionConfig(p=1.0, rgb_types=["blackout"], lidar_types=["blackout"]))
    by_corruption, by_control = corrupt(td.clone()), sensors_none(td.clone())
    for key in SENSOR_KEYS + tuple(k(m) for m in C.MODALITIES for k in (C.corrupted_key, C.corruption_type_key)):
        assert torch.equal(by_control[key], by_corruption[key]), key


def test_controls_apply_on_top_of_the_test_corruption():
    td = frames()
    corrupted = SensorCorruption(CorruptionConfig(p=0.5))(td.clone(), stream=0)
    out = sensors_ego(corrupted.clone())
    for key in SENSOR_KEYS:
        assert torch.equal(out[key][:, 0], corrupted[key][:, 0]), "the ego keeps its (corrupted) sensors"
    flags = out[C.corrupted_key("rgb")]
    assert torch.equal(flags[:, 0], corrupted[C.corrupted_key("rgb")][:, 0])
    assert torch.equal(flags[:, 1:], (td[C.RGB_AVAILABLE] & td[C.VALID])[:, 1:])


def test_meta_donors_are_other_linked_frames_of_the_same_slot():
    linked = torch.rand(50, 4, generator=torch.Generator().manual_seed(1)) > 0.3
    linked[:, 0] = True
    donors = meta_donors(linked, seed=3)
    rows = torch.arange(50)
    assert torch.equal(donors[:, 0], rows), "the ego keeps its own row"
    for j in range(1, 4):
        own = linked[:, j]
        assert torch.equal(donors[~own, j], rows[~own]), "unlinked slots keep their row"
        assert sorted(donors[own, j].tolist()) == rows[own].tolist(), "a permutation of the linked frames"
        assert (donors[own, j] != rows[own]).all(), "every linked frame gets another frame's metadata"
        assert linked[donors[own, j], j].all()
    assert torch.equal(meta_donors(linked, seed=3), donors), "deterministic"
    assert not torch.equal(meta_donors(linked, seed=4), donors)


def test_shuffle_meta_moves_collaborator_pose_and_speed_only():
    td = frames(b=8)
    out = shuffle_meta(td.clone(), td, seed=0)
    donors = meta_donors(td[C.VALID] & td[C.IN_RANGE], 0)
    slot = torch.arange(3)
    torch.testing.assert_close(out[C.POSE], td[C.POSE][donors, slot], rtol=0, atol=0)
    torch.testing.assert_close(out[C.SPEED], td[C.SPEED][donors, slot], rtol=0, atol=0)
    assert torch.equal(out[C.POSE][:, 0], td[C.POSE][:, 0]) and torch.equal(out[C.SPEED][:, 0], td[C.SPEED][:, 0])
    linked = (td[C.VALID] & td[C.IN_RANGE])[:, 1:]
    assert (out[C.SPEED][:, 1:][linked] != td[C.SPEED][:, 1:][linked]).all()
    for key in SENSOR_KEYS + (C.VALID, C.IN_RANGE, C.RGB_AVAILABLE, C.LIDAR_AVAILABLE):
        assert torch.equal(out[key], td[key]), key
    # the same frames get the same metadata whatever the batch they are in
    control = ShuffleMeta(td, seed=0)
    parts = [control(td[idx].clone()) for idx in (torch.tensor([5, 1]), torch.tensor([0, 2, 3, 4, 6, 7]))]
    for part, idx in zip(parts, (torch.tensor([5, 1]), torch.tensor([0, 2, 3, 4, 6, 7]))):
        assert torch.equal(part[C.POSE], out[C.POSE][idx]) and torch.equal(part[C.SPEED], out[C.SPEED][idx])
    with pytest.raises(KeyError, match="not in the split"):
        control(frames(b=12)[10:])


def test_control_names_are_checked():
    assert check_controls(CONTROLS) == list(CONTROLS) and set(CONTROL_PREFIX) == set(CONTROLS)
    with pytest.raises(ValueError, match="shuffle_meta"):
        check_controls(["none", "sensors"])
    with pytest.raises(ValueError, match="unknown"):
        make_control("all", frames())


# ------------------------------------------------------------- the blind method
def test_blind_reads_no_sensor_and_no_diagnostic_key():
    model = build("blind").eval()
    read = {key for stage in model.pipeline for key in stage.in_keys}
    assert not read & set(SENSOR_KEYS)
    for key in read:
        assert (key[-1] if isinstance(key, tuple) else key) not in C.DIAGNOSTIC_PREFIXES and key not in C.DIAGNOSTIC_ROOT_KEYS
    assert not any("encoder" in type(s).__name__.lower() for s in model.pipeline), "no encoders"

    td = frames(b=5, a=4, seed=2)
    with torch.no_grad():
        base = model(td.clone())["logit"]
        poked = td.clone()
        g = torch.Generator().manual_seed(7)
        poked[C.RGB_PIXELS] = torch.randint(0, 256, poked[C.RGB_PIXELS].shape, generator=g, dtype=torch.uint8)
        poked[C.LIDAR_POINTS] = poked[C.LIDAR_POINTS] * -3.0 + 1.0
        poked[C.LIDAR_MASK] = ~poked[C.LIDAR_MASK]
        poked = SensorCorruption(CorruptionConfig(p=0.7))(poked)  # diagnostic flags appear; unread
        poked[C.LABEL] = 1.0 - poked[C.LABEL]
        assert torch.equal(model(poked)["logit"], base), "sensor data or diagnostics changed the blind output"
        moved = td.clone()
        moved[C.POSE][:, 3] += torch.tensor([12.0, -5.0, 0.8])  # slot 3 is linked in every frame
        assert (model(moved)["logit"] - base).abs().min() > 0, "a collaborator's pose must matter"
        faster = td.clone()
        faster[C.SPEED][:, 2] += 4.0
        assert not torch.allclose(model(faster)["logit"], base), "a collaborator's speed must matter"


def test_blind_package_is_pose_speed_and_flags_per_link():
    model = build("blind").eval()
    td = frames(b=6, a=3)
    links = (td[C.VALID] & td[C.IN_RANGE]).float()
    links[:, 0] = 0
    with torch.no_grad():
        out = model(td.clone())
    assert model.message_values() == 3 + 1 + len(C.MODALITIES)
    assert torch.equal(model.package_bytes(out), links * (3 + 1 + 2) * 4)


# --------------------------------------------------------- end to end and CLI
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, data_cache):
    """Two finished tiny runs (single agent and blind) with every control."""
    from trainers.train import run

    root = tmp_path_factory.mktemp("control_runs")
    runs = {}
    for method in ("single_agent", "blind"):
        cfg = compose_config([*TINY, "trainer.epochs=1", f"data.cache_dir={data_cache}", f"method={method}",
                              f"run_dir={root / method}"])
        runs[method] = (root / method, run(cfg))
    return runs


def test_every_run_writes_the_control_metrics(tiny_runs):
    for method, (run_dir, result) in tiny_runs.items():
        stored = json.loads((run_dir / "metrics.json").read_text())
        for prefix in CONTROL_PREFIX.values():
            for metric in ("auroc", "adr", "eir", "f1", "package_size_kib"):
                assert f"{prefix}_{metric}" in stored, (method, prefix, metric)
        assert stored["sensors_none_frames"] == stored["frames"]
    # by construction: the single agent ignores its collaborators, the blind method every sensor
    single = tiny_runs["single_agent"][1]
    blind = tiny_runs["blind"][1]
    for metric in ("auroc", "adr", "eir", "ece"):
        for prefix in ("sensors_ego", "shuffle_meta"):
            assert single[f"{prefix}_{metric}"] == pytest.approx(single[metric], abs=1e-6, nan_ok=True), (prefix, metric)
        for prefix in ("sensors_none", "sensors_ego"):
            assert blind[f"{prefix}_{metric}"] == pytest.approx(blind[metric], abs=0, nan_ok=True), (prefix, metric)


def test_unknown_control_fails_before_training(tmp_path, data_cache):
    from trainers.train import run

    def never(*_):
        raise AssertionError("trained with a misspelt control")

    with pytest.raises(ValueError, match="eval.controls"):
        run(compose_config([*TINY, f"data.cache_dir={data_cache}", f"run_dir={tmp_path / 'r'}",
                            "eval.controls=[none,sensors]"]), trainer_hooks={"pre_epoch": [never]})


def test_eval_group_is_not_in_the_fingerprint():
    from a2maml.identity import fingerprint

    assert fingerprint(compose_config(["eval.controls=[none]"])) == fingerprint(compose_config([]))


def test_evaluate_command_rebuilds_the_run_and_writes_controls_json(tiny_runs, capsys):
    from trainers.evaluate import main

    run_dir, result = tiny_runs["single_agent"]
    main([f"run={run_dir}", "eval.controls=[none]"])
    printed = capsys.readouterr().out
    assert "| control | auroc | adr | eir |" in printed and "| none |" in printed
    controls = json.loads((run_dir / "controls.json").read_text())
    assert controls["controls"] == ["none"] and controls["fingerprint"] == result["fingerprint"]
    assert not [k for k in controls if k.startswith(("sensors_ego_", "shuffle_meta_"))]
    # the dataset's metadata control (a2maml/data/metadata_control.py): the run's own value, from the cache
    assert controls["metadata_fleet_auroc"] == pytest.approx(result["metadata_fleet_auroc"], abs=0, nan_ok=True)
    for metric in ("auroc", "adr", "eir", "ece", "package_size_kib"):  # the same model, the same test frames
        assert controls[f"sensors_none_{metric}"] == pytest.approx(result[f"sensors_none_{metric}"], abs=0, nan_ok=True)
    main([f"run={run_dir}", "eval.controls=[ego]", "eval.pose_errors=[2]"])  # a second call adds to controls.json
    controls = json.loads((run_dir / "controls.json").read_text())
    assert controls["controls"] == ["ego", "none"] and "sensors_none_auroc" in controls and "sensors_ego_auroc" in controls
    # the test-time localisation error: the single agent reads no collaborator, so nothing changes
    assert controls["pose_errors"] == [2.0] and controls["pose_error2_auroc"] == pytest.approx(result["auroc"], abs=0)
    assert "| pose error 2 m/deg |" in capsys.readouterr().out


def test_evaluate_command_errors_are_clear(tiny_runs, tmp_path):
    from trainers.evaluate import main

    with pytest.raises(SystemExit, match="does not exist"):
        main([f"run={tmp_path / 'nowhere'}"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no config.yaml"):
        main([f"run={tmp_path / 'empty'}"])
    run_dir, _ = tiny_runs["blind"]
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "config.yaml").write_text((run_dir / "config.yaml").read_text())
    with pytest.raises(SystemExit, match="last.pt does not exist"):
        main([f"run={copy}"])
    with pytest.raises(SystemExit, match="run=<dir>"):
        main(["eval.controls=[none]"])
    with pytest.raises(SystemExit, match="a2maml-evaluate: eval.controls"):
        main([f"run={run_dir}", "eval.controls=[nothing]"])
    with pytest.raises(SystemExit, match="a2maml-evaluate: eval.pose_errors"):
        main([f"run={run_dir}", "eval.pose_errors=[-1]"])
    with pytest.raises(SystemExit, match="another config"):  # an override that changes the model
        main([f"run={run_dir}", "method.fusion_dim=32"])


# ------------------------------------------------------------------- the report
def _write(root: Path, method, scenario, seed, auroc, adr, controls=None, controls_file=None, p=0.3):
    d = root / method / scenario / f"p{p}" / f"seed{seed}"
    d.mkdir(parents=True)
    m = {"method": method, "scenario": scenario, "p": p, "seed": seed, "auroc": auroc, "adr": adr, "eir": 0.7,
         "ece": 0.1, "package_size_kib": 0.5, "fingerprint": f"f{method}{seed}", **(controls or {})}
    (d / "metrics.json").write_text(json.dumps(m))
    if controls_file is not None:
        (d / "controls.json").write_text(json.dumps({"fingerprint": f"f{method}{seed}", **controls_file}))


def _controls(auroc, adr):
    return {f"{prefix}_{k}": v for prefix in CONTROL_PREFIX.values() for k, v in (("auroc", auroc), ("adr", adr))}


def test_report_has_the_sensor_blind_controls_table(tmp_path):
    from trainers.report import report

    for seed, (a, b) in enumerate(((0.80, 0.70), (0.84, 0.72))):
        _write(tmp_path, "a2maml", "left_turn", seed, a, 0.6, _controls(0.75, 0.5))
        _write(tmp_path, "blind", "left_turn", seed, b, 0.55, _controls(b, 0.55))
    _write(tmp_path, "v2x_vit", "left_turn", 0, 0.9, 0.8)  # an older run: no control keys
    _write(tmp_path, "v2vnet", "left_turn", 0, 0.76, 0.6, controls_file=_controls(0.5, 0.1))  # controls.json only
    text = report(tmp_path, qualitative=False).read_text()
    section = text.split("## Sensor-blind controls, p = 0.3")[1].split("\n## ")[0]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in section.splitlines() if line.startswith("| ")}
    assert "AUROC − blind" in rows["method"], "no metadata control in these runs: blind is the reference"
    assert "| 0.820±0.028 | 60.0±0.0 | 0.750±0.000 | 50.0±0.0 |" in rows["A2MAML"]
    assert rows["A2MAML"].endswith("| +0.110 * |"), "0.82 - 0.71, above both spreads (0.028 + 0.014)"
    assert rows["Sensor-blind"].endswith("| (reference) |")
    assert rows["V2X-ViT"].count("| – ") == 6 and rows["V2X-ViT"].endswith("| +0.190 * |")
    assert "| 0.500 | 10.0 |" in rows["V2VNet"], "controls.json fills in what metrics.json lacks"
    assert "| Sensor-blind |" in text.split("## Table 1 layout")[1]
    claims = text.split("## The paper's claims")[1].split("\n## ")[0]
    assert ("Left Turn, p = 0.3: A2MAML's AUROC is clearly above the sensor-blind control's: holds "
            "(A2MAML 0.820±0.028, blind 0.710±0.014; clearly above it: V2VNet, V2X-ViT, A2MAML)") in claims
    assert "Sensor-blind" not in claims.replace("sensor-blind control", ""), "blind is a control, not a competitor"


def test_report_checks_whether_the_benchmark_needs_the_sensors(tmp_path):
    """The benchmark's validity checks: each verdict follows its threshold on the runs' mean AUROC."""
    from trainers.report.aggregate import aggregate
    from trainers.report.claims import benchmark_checks
    from trainers.report.gather import gather

    ego = lambda a: {f"{p}_{k}": v for p in ("sensors_none", "sensors_ego", "shuffle_meta")
                     for k, v in (("auroc", a), ("adr", 0.5))}
    for seed in (0, 1):
        _write(tmp_path, "blind", "overtaking", seed, 0.60, 0.5)
        _write(tmp_path, "single_agent", "overtaking", seed, 0.66, 0.5)
        _write(tmp_path, "v2x_vit", "overtaking", seed, 0.70, 0.5, controls=ego(0.67))  # gain 0.04, 0.03 removed
        _write(tmp_path, "v2vnet", "overtaking", seed, 0.68, 0.5, controls=ego(0.679))  # gain 0.02, nearly none removed
    lines = benchmark_checks(aggregate(gather(tmp_path)))
    assert len(lines) == 1
    line = lines[0]
    assert "blind 0.600 <= 0.70: holds" in line
    assert "single agent 0.660 >= blind + 0.05: holds" in line
    assert "best collaborative (V2X-ViT) 0.700 >= single + 0.03: holds" in line
    assert "V2X-ViT's gain over the single agent (+0.040) is at least half removed" in line
    assert line.split("V2X-ViT's gain")[1].split(";")[0].endswith("holds")
    assert line.split("V2VNet's gain")[1].split(";")[0].endswith("**does not hold**")
