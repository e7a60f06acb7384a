"""Faults in the messages (a2maml/data/messages.py): localisation error and packet loss per
(frame, collaborator), the test-time pose-error evaluation, and what the oracle and the metrics
make of a faulted message."""
from __future__ import annotations

import math

import pytest
import torch
from omegaconf import OmegaConf

from a2maml import contract as C
from a2maml.data.controls import check_pose_errors, pose_error, pose_error_prefix
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.data.messages import MESSAGE_FAULT_TYPES, apply_message_faults
from a2maml.testing import random_batch

POSE, DROP = MESSAGE_FAULT_TYPES.index("pose"), MESSAGE_FAULT_TYPES.index("drop")


def _batch(n=512, agents=4, seed=0):
    torch.manual_seed(seed)
    td = random_batch(n, agents, 16, 16, 32)
    td.set(C.INDEX, torch.arange(n))
    in_range = td.get(C.IN_RANGE).clone()
    in_range[: n // 4, 2] = False  # some collaborators out of range, some slots padded
    td.set(C.IN_RANGE, in_range)
    valid = td.get(C.VALID).clone()
    valid[n // 4: n // 2, 3] = False
    td.set(C.VALID, valid)
    return td


def _linked(td):
    link = td.get(C.VALID) & td.get(C.IN_RANGE)
    link[:, 0] = False
    return link


def test_message_faults_hit_linked_collaborators_only_at_rate_p_with_the_configured_error():
    td = _batch()
    before, linked = td.clone(), _linked(td)
    out = SensorCorruption(CorruptionConfig(p=0.0, message_p=0.4, pose_std_m=2.0, pose_std_deg=3.0))(td)
    kind = out.get(C.MESSAGE_FAULT).long()
    faulted = kind >= 0
    assert not faulted[~linked].any()  # never the ego, a padded slot or an out-of-range one
    assert faulted[linked].float().mean().item() == pytest.approx(0.4, abs=0.05)
    assert (kind[faulted] == POSE).float().mean().item() == pytest.approx(0.5, abs=0.08)  # types drawn uniformly
    delta = out.get(C.POSE) - before.get(C.POSE)
    delta[..., 2] = torch.atan2(torch.sin(delta[..., 2]), torch.cos(delta[..., 2]))
    mis_posed = kind == POSE
    assert torch.equal(out.get(C.POSE)[~mis_posed], before.get(C.POSE)[~mis_posed])  # the others bit-identical
    std = delta[mis_posed].std(0)
    assert std[0].item() == pytest.approx(2.0, rel=0.2) and std[1].item() == pytest.approx(2.0, rel=0.2)
    assert std[2].item() == pytest.approx(math.radians(3.0), rel=0.2)
    assert abs(delta[mis_posed].mean(0)[0].item()) < 0.4  # zero-mean
    # a dropped message is a link that is down this frame; nothing else changes
    assert torch.equal(out.get(C.IN_RANGE), before.get(C.IN_RANGE) & (kind != DROP))
    assert torch.equal(out.get(C.LIDAR_POINTS), before.get(C.LIDAR_POINTS))
    assert torch.equal(out.get(C.SPEED), before.get(C.SPEED))


def test_message_faults_are_deterministic_and_leave_the_sensor_corruption_as_it_was():
    td = _batch(128)
    with_faults = SensorCorruption(CorruptionConfig(p=0.5, message_p=0.5))
    plain = SensorCorruption(CorruptionConfig(p=0.5))
    a, b, c = with_faults(td.clone(), stream=3), with_faults(td.clone(), stream=3), plain(td.clone(), stream=3)
    assert torch.equal(a.get(C.POSE), b.get(C.POSE)) and torch.equal(a.get(C.MESSAGE_FAULT), b.get(C.MESSAGE_FAULT))
    for m in C.MODALITIES:
        assert torch.equal(a.get(C.corrupted_key(m)), c.get(C.corrupted_key(m)))
    assert torch.equal(a.get(C.RGB_PIXELS), c.get(C.RGB_PIXELS))
    assert C.MESSAGE_FAULT not in c.keys(include_nested=True)  # off: the batch is what it always was
    # a frame is faulted the same way wherever it is in the batch
    perm = torch.randperm(128)
    d = with_faults(td.clone()[perm], stream=3)
    assert torch.equal(d.get(C.MESSAGE_FAULT), a.get(C.MESSAGE_FAULT)[perm])
    # another stream (a training epoch) draws other faults
    e = with_faults(td.clone(), stream=4)
    assert not torch.equal(e.get(C.MESSAGE_FAULT), a.get(C.MESSAGE_FAULT))


def test_frame_mode_faults_every_linked_collaborator_of_a_frame_at_once():
    td = _batch(256)
    linked = _linked(td)
    out = SensorCorruption(CorruptionConfig(p=0.0, mode="frame", message_p=0.5, message_types=["pose"]))(td)
    faulted = out.get(C.MESSAGE_FAULT) >= 0
    hit = faulted.any(1)
    assert torch.equal(faulted[hit], linked[hit])
    assert 0.35 < hit.float().mean().item() < 0.65


@pytest.mark.parametrize("override, key", [
    (dict(message_p=1.5), "corruption.message_p"),
    (dict(message_types=["spoof"]), "corruption.message_types"),
    (dict(pose_std_m=-1.0), "corruption.pose_std_m"),
    (dict(pose_std_deg=float("nan")), "corruption.pose_std_deg"),
])
def test_bad_message_fault_settings_are_refused_by_name(override, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        SensorCorruption(CorruptionConfig(**override))


def test_the_oracle_rejects_a_mis_posed_collaborator_and_the_metrics_count_it():
    from a2maml.metrics import EvalMetrics
    from a2maml.models.stages import OracleSelection, corrupted_sources

    td = _batch(64)
    td = SensorCorruption(CorruptionConfig(p=0.0, message_p=0.5, message_types=["pose"]))(td)
    faulted = td.get(C.MESSAGE_FAULT) >= 0
    assert faulted.any()
    flags = corrupted_sources(td, C.MODALITIES)
    assert torch.equal(flags, faulted[..., None].expand_as(flags))  # p = 0: the sensors are clean
    out = OracleSelection(C.MODALITIES)(td)
    for m in C.MODALITIES:
        accepted = out.get(C.select_key(m)) > 0.5
        assert not (accepted & faulted).any()
        assert accepted[_linked(td) & ~faulted & td.get(C.available_key(m))].all()
    out.set(C.LOGIT, torch.zeros(64))
    out.set(C.LABEL, (torch.arange(64) % 2).float())
    out.set(C.PACKAGE_BYTES, torch.ones(64, 4))
    out.set(C.LINK, _linked(td))
    metrics = EvalMetrics(C.MODALITIES)
    metrics.update(out)
    result = metrics.compute()
    assert result["accept_rate_message_fault"] == 0.0 and result["accept_rate_clean"] == 1.0


def test_test_time_pose_error_faults_every_linked_collaborator_and_zero_changes_nothing():
    td = _batch(128)
    linked = _linked(td)
    out = pose_error(1.0, seed=0)(td.clone())
    assert torch.equal(out.get(C.MESSAGE_FAULT) >= 0, linked)
    assert not torch.equal(out.get(C.POSE)[linked], td.get(C.POSE)[linked])
    zero = pose_error(0.0)(td.clone())
    assert torch.allclose(zero.get(C.POSE), td.get(C.POSE), atol=1e-6)
    assert pose_error_prefix(0.5) == "pose_error0.5" and pose_error_prefix(2) == "pose_error2"
    with pytest.raises(ValueError, match="eval.pose_errors"):
        check_pose_errors([1.0, -0.5])
    with pytest.raises(ValueError, match="eval.pose_errors"):
        check_pose_errors([float("inf")])
    # the test corruption's own message faults are kept where the control does not fire again
    dropped = SensorCorruption(CorruptionConfig(p=0.0, message_p=1.0, message_types=["drop"]))(td.clone())
    again = pose_error(1.0)(dropped)
    assert ((again.get(C.MESSAGE_FAULT) == DROP) == linked).all()


def test_a_mis_posed_collaborator_moves_its_lidar_raster_in_the_ego_frame():
    """The fault reaches the model: the BEV raster of a collaborator is placed by its pose."""
    from a2maml.modalities.lidar import to_ego_frame

    td = _batch(8)
    pts = td.get(C.LIDAR_POINTS)[:, 1]
    faulted = apply_message_faults(td.clone(), 0, 0, 1.0, ["pose"], 3.0, 0.0)
    moved = to_ego_frame(pts, faulted.get(C.POSE)[:, 1]) - to_ego_frame(pts, td.get(C.POSE)[:, 1])
    shift = faulted.get(C.POSE)[:, 1, :2] - td.get(C.POSE)[:, 1, :2]
    assert torch.allclose(moved[..., :2], shift[:, None].expand_as(moved[..., :2]), atol=1e-4)


def test_message_faults_off_keep_the_fingerprint_and_on_make_a_new_one():
    from tests.test_configs import compose_config
    from a2maml.identity import fingerprint

    def without(overrides):  # a run directory from before the message faults lacks the keys
        cfg = OmegaConf.create(OmegaConf.to_container(compose_config(overrides), resolve=True))
        for key in ("message_p", "message_types", "pose_std_m", "pose_std_deg"):
            del cfg.corruption[key]
        return fingerprint(cfg)

    assert fingerprint(compose_config([])) == without([])
    assert fingerprint(compose_config(["corruption.pose_std_m=3"])) == without([])  # no message faulted
    on = fingerprint(compose_config(["corruption.message_p=0.3"]))
    assert on != without([])
    assert fingerprint(compose_config(["corruption.message_p=0.3", "corruption.pose_std_m=3"])) != on


def test_report_has_the_pose_error_table_from_metrics_or_controls_json(tmp_path):
    from tests.test_controls import _write
    from trainers.report import report

    for seed, (plain, at2) in enumerate(((0.80, 0.70), (0.84, 0.74))):
        _write(tmp_path, "a2maml", "overtaking", seed, plain, 0.6,
               {"pose_error0.5_auroc": plain - 0.01, "pose_error2_auroc": at2})
    _write(tmp_path, "single_agent", "overtaking", 0, 0.70, 0.5,
           controls_file={"pose_error0.5_auroc": 0.70, "pose_error2_auroc": 0.70})  # from trainers.evaluate
    _write(tmp_path, "v2vnet", "overtaking", 0, 0.75, 0.5)  # a run without them: no row
    text = report(tmp_path, qualitative=False).read_text()
    section = text.split("## Localisation error at test time, p = 0.3")[1].split("\n## ")[0]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in section.splitlines() if line.startswith("| ")}
    assert rows["method"].endswith("| no error | 0.5 m/deg | 2 m/deg |")
    assert rows["A2MAML"].endswith("| 2 | 0.820±0.028 | 0.810±0.028 | 0.720±0.028 |")
    assert rows["Single-Agent"].endswith("| 1 | 0.700 | 0.700 | 0.700 |")
    assert "V2VNet" not in rows


def test_the_messages_corruption_option_adds_faulty_messages_to_the_default_sensor_corruption():
    from tests.test_configs import compose_config

    cfg = compose_config(["corruption=messages"])
    default = compose_config([])
    assert cfg.corruption.message_p == 0.3 and default.corruption.message_p == 0.0
    assert cfg.corruption.p == default.corruption.p and list(cfg.corruption.message_types) == list(MESSAGE_FAULT_TYPES)


def test_the_mutual_observation_check_flags_a_pose_that_both_lidars_contradict():
    """benchmarks/pose_consistency.py (the measurement in docs/method.md): a collaborator
    8 m ahead that the ego's LiDAR sees as obstacle returns, and whose LiDAR sees the ego's body,
    scores lower (more consistent) with its true pose than with one 6 m off onto free road; with no
    return near either place the pair has no evidence."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "pose_consistency", Path(__file__).resolve().parents[1] / "benchmarks" / "pose_consistency.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ground, top = mod.GROUND_Z - 0.2, mod.GROUND_Z + 1.0
    # the ego: obstacle returns on the collaborator's body at (8, 0), ground returns on the road at (8, 6)
    ego = torch.tensor([[[8.0, 0.0, top], [8.3, 0.2, top], [8.0, 6.0, ground], [8.2, 6.3, ground]]])
    # the collaborator (at x = 8, facing the ego: yaw pi): the ego's body 8 m ahead of it
    collab = torch.tensor([[[8.0, 0.0, top], [8.2, 0.3, top], [30.0, 0.0, ground], [31.0, 0.0, ground]]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    true = torch.tensor([[8.0, 0.0, math.pi]])
    off = torch.tensor([[8.0, 6.0, math.pi]])
    s_true, e_true = mod.consistency(ego, mask, collab, mask, true)
    s_off, e_off = mod.consistency(ego, mask, collab, mask, off)
    assert bool(e_true) and bool(e_off)
    assert float(s_true) < 0.0 < float(s_off), (float(s_true), float(s_off))
    far = torch.tensor([[80.0, 40.0, 0.0]])
    _, e_far = mod.consistency(ego, mask, collab + torch.tensor([200.0, 0.0, 0.0]), mask, far)
    assert not bool(e_far)
