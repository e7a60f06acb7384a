"""Hardening (issue 12): no code runs from a dataset, no NaN is scored, one faulty message
cannot poison a batch."""
from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.data.generate import ensure_dataset
from a2maml.data.storage import DatasetError, _file_sizes, open_dataset
from a2maml.metrics import EvalMetrics
from a2maml.sim import SimConfig
from a2maml.testing import random_batch
from tests.conftest import build


class Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_in_a_dataset_directory_is_refused_and_never_run(tmp_path):
    sim = SimConfig(episode_length=6)
    sim.camera.height = sim.camera.width = 12
    path, _ = ensure_dataset(tmp_path / "cache", "overtaking", sim, {"train": 1, "test": 1}, seed=0, progress=False)
    split = path / "train"
    td = TensorDict.load_memmap(str(split)).to_tensordict()
    marker = tmp_path / "pwned"
    td.set_non_tensor("note", Payload(marker))
    shutil.rmtree(split)
    td.memmap(str(split))
    meta = json.loads((path / "meta.json").read_text())
    meta["splits"]["train"]["files"] = _file_sizes(split)  # a careful attacker keeps the sizes right
    (path / "meta.json").write_text(json.dumps(meta))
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
