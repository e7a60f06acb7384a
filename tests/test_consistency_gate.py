"""The cross-agent consistency gate (a2maml/data/consistency.py) and its evaluation
(a2maml/heldout.py evaluate_consistency_gate)."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from a2maml import contract as C
from a2maml.config import EvalConfig
from a2maml.data.consistency import ConsistencyGate, consistency_scores, occupancy
from a2maml.data.corruption import CorruptionConfig, SensorCorruption
from a2maml.evaluation import evaluate_method
from a2maml.heldout import check_heldout, evaluate_consistency_gate
from tests.conftest import build
from tests.test_heldout import _split

POINTS = 96


def _scene(frames=32, agents=3, seed=0, spread=12.0):
    """Frames of one world each: objects (2 m boxes above the ground) the agents' LiDARs see from their
    poses (ego at the origin, collaborators within ``spread`` m), returns in each sensor's frame."""
    td = _split(trails=frames // 4, frames=4, agents=agents, seed=seed)
    g = torch.Generator().manual_seed(seed)
    b = td.batch_size[0]
    pose = torch.zeros(b, agents, 3)
    pose[:, 1:, :2] = (torch.rand(b, agents - 1, 2, generator=g) * 2 - 1) * spread
    pose[:, 1:, 2] = (torch.rand(b, agents - 1, generator=g) * 2 - 1) * math.pi
    objects = (torch.rand(b, 10, 2, generator=g) * 2 - 1) * 25  # per frame, the world's objects (ego frame)
    # each agent sees 5 of the 10 (the others hidden from it), so honest scans share most, not all, cells
    seen = torch.rand(b, agents, 10, generator=g).argsort(-1)[..., :5]
    pick = torch.gather(seen, 2, torch.randint(0, 5, (b, agents, POINTS), generator=g))
    world = torch.gather(objects[:, None].expand(b, agents, 10, 2), 2, pick[..., None].expand(b, agents, POINTS, 2))
    world = world + torch.rand(b, agents, POINTS, 2, generator=g) * 2 - 1  # on the box's footprint
    dx, dy = world[..., 0] - pose[..., 0, None], world[..., 1] - pose[..., 1, None]
    c, s = torch.cos(pose[..., 2])[..., None], torch.sin(pose[..., 2])[..., None]
    local = torch.stack([c * dx + s * dy, -s * dx + c * dy, torch.full_like(dx, -0.5)], -1)  # above the ground
    td.set(C.POSE, pose)
    td.set(C.LIDAR_POINTS, local)
    td.set(C.LIDAR_MASK, torch.ones(b, agents, POINTS, dtype=torch.bool))
    for m in C.MODALITIES:  # every agent holds both sensors
        td.set(C.available_key(m), torch.ones(b, agents, dtype=torch.bool))
    return td


def test_returns_land_in_the_ego_frame_grid_where_the_world_has_them():
    td = _scene(frames=4)
    occ = occupancy(td)
    # every agent's returns, moved by its own pose, fall on the same world cells: the ego's and a
    # collaborator's occupied cells overlap (nothing of the world moved with the sensor)
    assert occ.shape[:2] == (4, 3) and occ.any()
    shared = (occ[:, 0] & occ[:, 1]).flatten(1).sum(-1)
    assert (shared > 0).all()


def test_an_honest_message_scores_high_a_replayed_one_low_and_one_with_nothing_to_compare_has_no_score():
    td = _scene(frames=16, seed=1)
    replayed = td.clone()
    other = _scene(frames=16, seed=2)  # another world's scan, sent with this frame's pose
    replayed.get(C.LIDAR_POINTS)[:, 2] = other.get(C.LIDAR_POINTS)[:, 2]
    honest, faked = consistency_scores(td), consistency_scores(replayed)
    assert honest[:, 0].isnan().all()  # the ego is never scored
    assert float(honest[:, 1:].nanmean()) > 0.6
    assert float(faked[:, 2].nanmean()) < 0.35 < float(honest[:, 2].nanmean())
    far = td.clone()
    far.get(C.POSE)[:, 2, :2] = 500.0  # out of every other agent's reach: nothing to check
    assert consistency_scores(far)[:, 2].isnan().all()


def test_the_gate_drops_whole_messages_below_its_threshold_and_keeps_the_ego_and_the_unscored():
    val = _scene(frames=32, seed=3)
    gate = ConsistencyGate.fit(val, ["rgb", "lidar"], quantile=0.1)
    assert 0.0 < gate.threshold < 1.0
    test = _scene(frames=32, seed=4)
    replayed = test.clone()
    replayed.get(C.LIDAR_POINTS)[:, 2] = _scene(frames=32, seed=5).get(C.LIDAR_POINTS)[:, 2]
    fault = torch.full((32, 3), -1, dtype=torch.int8)
    fault[:, 2] = 3  # a content fault's id: what the detection metrics count as faulted
    replayed.set(C.MESSAGE_FAULT, fault)
    replayed.get(C.POSE)[:4, 1, :2] = 500.0  # collaborator 1 of the first frames: unscored, kept
    gate.records = []
    out = gate(replayed.clone())
    for m in ("rgb", "lidar"):  # a dropped message loses every modality; the ego keeps its own
        assert out.get(C.available_key(m))[:, 0].all()
        assert torch.equal(out.get(C.available_key(m))[:, 2], out.get(C.available_key("lidar"))[:, 2])
    assert out.get(C.available_key("lidar"))[:4, 1].all()
    metrics = gate.detection_metrics()
    assert metrics["consistency_detect_auroc"] > 0.8
    assert metrics["consistency_drop_rate_faulted"] > 2 * metrics["consistency_drop_rate_honest"]
    assert 0.0 < metrics["consistency_scored_share"] < 1.0


@pytest.mark.parametrize("q", [0.0, 1.0, -0.1, "x", True])
def test_a_bad_consistency_quantile_is_refused_naming_the_key(q):
    with pytest.raises(ValueError, match="eval.consistency_gate_quantile") as err:
        check_heldout(replace(EvalConfig(), consistency_gate=True, consistency_gate_quantile=q), CorruptionConfig())
    assert "\n" not in str(err.value)


def test_the_gate_needs_lidar_and_enough_messages_to_fit():
    with pytest.raises(ValueError, match="consistency_gate compares the agents' LiDAR"):
        ConsistencyGate.fit(_scene(frames=8), ["rgb"])
    far = _scene(frames=8)
    far.get(C.POSE)[:, 1:, :2] = 500.0
    with pytest.raises(ValueError, match="holds 0 collaborator messages"):
        ConsistencyGate.fit(far, ["rgb", "lidar"])


def test_the_gated_evaluation_writes_its_keys_and_moves_nothing_the_evaluation_uses():
    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    train, val, test = _scene(seed=0), _scene(seed=1), _scene(seed=2)
    corruption = SensorCorruption(CorruptionConfig(p=0.5))
    device = torch.device("cpu")
    before = evaluate_method(model, test, corruption, device)
    rng = torch.get_rng_state()
    cfg = replace(EvalConfig(), consistency_gate=True, heldout_messages=["replay", "stale"], heldout_message_p=0.5)
    out = evaluate_consistency_gate(model, train, val, test, corruption, device, cfg)
    assert torch.equal(torch.get_rng_state(), rng)
    assert evaluate_method(model, test, corruption, device) == pytest.approx(before, nan_ok=True)
    for key in ("consistency_auroc", "consistency_bytes_per_frame", "consistency_drop_rate_honest", "consistency_threshold",
                "message_replay_consistency_auroc", "message_replay_consistency_detect_auroc",
                "message_replay_consistency_drop_rate_faulted", "message_stale_consistency_drop_rate_honest"):
        assert key in out, key
    assert out["message_replay_consistency_drop_rate_faulted"] > out["message_replay_consistency_drop_rate_honest"]
    assert evaluate_consistency_gate(model, train, val, test, corruption, device, cfg) == pytest.approx(out, nan_ok=True)
    assert evaluate_consistency_gate(model, train, val, test, corruption, device, EvalConfig()) == {}  # off by default


def test_the_report_puts_the_consistency_gate_beside_each_message_fault():
    from trainers.report.robustness import message_rows

    from trainers.report.robustness import _stats

    run = {"method": "a2maml", "scenario": "left_turn", "p": 0.3, "seed": 0, "auroc": 0.80, "message_replay_auroc": 0.76,
           "message_replay_matched_adr": 0.5, "message_replay_accept_rate_message_fault": 0.7,
           "message_replay_accept_rate_clean": 0.95, "message_replay_consistency_auroc": 0.79,
           "message_replay_consistency_drop_rate_faulted": 0.6, "message_replay_consistency_drop_rate_honest": 0.05}
    stats = _stats([run])
    lines = message_rows(stats, "left_turn", 0.3, ["a2maml"])
    assert "AUROC behind the consistency gate" in lines[0] and "gate drops: faulted / honest" in lines[0]
    assert lines[2].endswith("| 0.790 | 60 / 5 |"), lines[2]
    del stats[("a2maml", "left_turn", 0.3)]["message_replay_consistency_auroc"]  # not scored behind the gate
    assert "consistency" not in message_rows(stats, "left_turn", 0.3, ["a2maml"])[0]


def test_without_enough_messages_to_compare_the_gated_evaluation_is_skipped_with_a_warning(caplog):
    torch.manual_seed(0)
    model = build("a2maml", 3, ["encoder.rgb.widths=[4,8,8]"])
    far = [_scene(seed=s) for s in (0, 1, 2)]
    for td in far:
        td.get(C.POSE)[:, 1:, :2] = 500.0  # no collaborator within another agent's reach
    cfg = replace(EvalConfig(), consistency_gate=True)
    with caplog.at_level("WARNING"):
        out = evaluate_consistency_gate(model, *far, SensorCorruption(CorruptionConfig()), torch.device("cpu"), cfg)
    assert out == {}
    assert "eval.consistency_gate is not evaluated" in caplog.text and "holds 0 collaborator messages" in caplog.text
    # validation too small, the train split enough: fitted on the train split
    train = _scene(seed=0)
    out = evaluate_consistency_gate(model, train, far[1], far[2], SensorCorruption(CorruptionConfig()), torch.device("cpu"), cfg)
    assert "consistency_threshold" in out
