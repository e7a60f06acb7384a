"""Kinematic balancing: the ego's speed and zone distance carry no label information."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.data.balance import BalanceConfig, balance_split, balanced_indices, kinematic_cells


def _frames(speed, zone, label):
    n = len(label)
    agents = TensorDict({"speed": torch.stack([torch.as_tensor(speed, dtype=torch.float32),
                                               torch.zeros(n)], 1)}, batch_size=[n, 2])
    td = TensorDict({C.AGENTS: agents, C.LABEL: torch.as_tensor(label, dtype=torch.float32),
                     C.INDEX: torch.arange(n)}, batch_size=[n])
    if zone is not None:
        td.set(C.ZONE_DISTANCE, torch.as_tensor(zone, dtype=torch.float32))
    return td


def test_every_kept_cell_holds_as_many_brake_as_no_brake_frames():
    # cell (speed 0-1, zone 0-4): 3 brake, 1 no-brake -> 1 + 1; cell (speed 5-6, zone 0-4): no brake -> dropped;
    # cell (speed 0-1, zone -8..-4): 2 + 2 -> all four; the no-brake frame at speed 2.5 is alone -> dropped
    speed = [0.2, 0.5, 0.9, 0.1, 5.5, 5.2, 0.3, 0.4, 0.6, 0.7, 2.5]
    zone = [1.0, 2.0, 3.0, 0.5, 1.0, 2.0, -5.0, -6.0, -7.0, -4.5, 1.0]
    label = [1, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0]
    cfg = BalanceConfig(mode="kinematics", speed_bin=1.0, zone_bin=4.0)
    idx = balanced_indices(_frames(speed, zone, label), cfg).tolist()
    assert idx == sorted(idx) and len(set(idx)) == len(idx)
    assert 3 in idx and len([i for i in idx if i in (0, 1, 2)]) == 1  # the lone no-brake frame and one brake frame
    assert {6, 7, 8, 9} <= set(idx) and not {4, 5, 10} & set(idx)
    assert len(idx) == 6
    # the same frames on every call (seeded); another seed may take another brake frame of cell 1
    assert balanced_indices(_frames(speed, zone, label), cfg).tolist() == idx


def test_without_zone_distance_the_cells_are_speed_bins_only():
    td = _frames([0.2, 0.4, 3.3, 3.6], None, [1, 0, 1, 1])
    assert kinematic_cells(td, BalanceConfig()).tolist()[:2] == [0, 0]
    assert balanced_indices(td, BalanceConfig(mode="kinematics")).tolist() == [0, 1]


def test_balancing_keeps_the_corruption_index_and_mode_none_keeps_every_frame():
    td = _frames([0.2, 0.4, 0.3, 3.6], [0.0, 0.0, 0.0, 0.0], [1, 0, 1, 1])
    kept = balance_split(td, BalanceConfig(mode="kinematics", seed=3))
    assert kept.batch_size[0] == 2 and 1 in kept[C.INDEX].tolist()
    assert balance_split(td, BalanceConfig(mode="none")) is td


def test_a_split_with_no_mixed_cell_is_a_clear_error():
    with pytest.raises(ValueError, match="kept no frame of the test split"):
        balance_split(_frames([0.2, 3.0], [0.0, 0.0], [1, 0]), BalanceConfig(mode="kinematics"), "test")


@pytest.mark.parametrize("field,value", [("mode", "all"), ("speed_bin", 0.0), ("zone_bin", float("nan"))])
def test_bad_balance_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=f"data.balance.{field}"):
        BalanceConfig(**{field: value}).validate()


def test_simulated_frames_carry_the_zone_distance_and_balancing_removes_the_speed_prior(tmp_path):
    """On generated left-turn trails (the behaviour policy of data generation), balancing leaves a
    50/50 label that the ego's speed does not rank (the benchmark requires <= 0.65; checked with a margin)."""
    from a2maml.data.generate import ensure_dataset
    from a2maml.sim.config import CameraConfig, LidarConfig, SimConfig
    from a2maml.sim.labelstats import auroc

    sim = SimConfig(camera=CameraConfig(height=16, width=16), lidar=LidarConfig(channels=4, azimuth_steps=16))
    _, splits = ensure_dataset(tmp_path, "left_turn", sim, {"train": 60, "test": 2}, seed=0, progress=False)
    td = splits["train"]
    zone = td[C.ZONE_DISTANCE]
    assert zone.dtype == torch.float32 and torch.isfinite(zone).all()
    assert zone.min() < 0 < zone.max()  # trails start before the zone, some frames are inside it
    kept = balance_split(td, BalanceConfig(mode="kinematics"))
    y = kept[C.LABEL].numpy()
    assert 0.45 < y.mean() < 0.55 and kept.batch_size[0] >= 200
    assert auroc(kept[C.SPEED][:, 0].numpy(), y, direction_free=True) < 0.58
