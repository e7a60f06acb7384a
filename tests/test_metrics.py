"""Evaluation metrics: ADR/EIR on crafted predictions, and ADR split by who sees the hazard."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from a2maml import contract as C
from a2maml.metrics import EvalMetrics


def _frames(labels, logits, ego_sees, collab_sees, linked):
    b = len(labels)
    vis = torch.zeros(b, 2, dtype=torch.bool)
    vis[:, 0] = torch.tensor(ego_sees)
    vis[:, 1] = torch.tensor(collab_sees)
    agents = TensorDict({"rgb": {"hazard_visible": vis.clone(), "available": torch.ones(b, 2, dtype=torch.bool)},
                         "lidar": {"hazard_visible": torch.zeros(b, 2, dtype=torch.bool),
                                   "available": torch.ones(b, 2, dtype=torch.bool)},
                         "valid": torch.ones(b, 2, dtype=torch.bool), "in_range": torch.ones(b, 2, dtype=torch.bool)},
                        batch_size=[b, 2])
    td = TensorDict({C.AGENTS: agents, C.LABEL: torch.tensor(labels, dtype=torch.float32),
                     "logit": torch.tensor(logits, dtype=torch.float32)}, batch_size=[b])
    links = torch.zeros(b, 2, dtype=torch.bool)
    links[:, 1] = torch.tensor(linked)
    return td, links


def test_adr_eir_and_adr_by_hazard_visibility():
    # 6 brake frames: 2 the ego sees (1 detected), 2 only the collaborator sees (both detected),
    # 1 seen by an unlinked collaborator only (= nobody linked; missed), 1 nobody sees (detected);
    # 2 non-brake frames, one false alarm.
    labels = [1, 1, 1, 1, 1, 1, 0, 0]
    logits = [5, -5, 5, 5, -5, 5, 5, -5]
    ego = [1, 1, 0, 0, 0, 0, 0, 0]
    collab = [0, 0, 1, 1, 1, 0, 0, 0]
    linked = [1, 1, 1, 1, 0, 1, 1, 1]
    td, links = _frames(labels, logits, ego, collab, linked)
    m = EvalMetrics(["rgb", "lidar"])
    m.update(td, torch.zeros(8, 2), links)
    out = m.compute()
    assert math.isclose(out["adr"], 4 / 6, rel_tol=1e-6)
    assert math.isclose(out["eir"], 5 / 8, rel_tol=1e-6)
    assert out["adr_ego_sees"] == 0.5 and out["adr_only_collaborators_see"] == 1.0
    assert out["adr_nobody_sees"] == 0.5
    assert math.isclose(out["share_only_collaborators_see"], 2 / 6)
    assert math.isclose(sum(out[f"share_{g}"] for g in ("ego_sees", "only_collaborators_see", "nobody_sees")), 1.0)


def test_scores_at_another_threshold_equal_a_pass_at_that_threshold():
    """``at_threshold`` rescoring the kept probabilities (the matched-rate metrics, without
    another forward pass) equals scoring the same frames with that threshold from the start,
    and the validation-matched threshold brakes on exactly the expert's share of frames."""
    from a2maml.evaluation import matched_metrics

    g = torch.Generator().manual_seed(3)
    labels = (torch.rand(40, generator=g) < 0.3).float().tolist()
    logits = (torch.randn(40, generator=g) * 2).tolist()
    flags = (torch.rand(3, 40, generator=g) < 0.5).int().tolist()
    td, links = _frames(labels, logits, *flags)
    td.set(C.TRAIL_ID, torch.arange(40) // 10)
    td.set(C.FRAME_ID, torch.arange(40) % 10)
    at_half = EvalMetrics(["rgb", "lidar"])
    at_half.update(td, torch.zeros(40, 2), links)
    for threshold in (0.2, 0.5, 0.83):
        fresh = EvalMetrics(["rgb", "lidar"], threshold=threshold)
        fresh.update(td, torch.zeros(40, 2), links)
        want, got = fresh.compute(), at_half.at_threshold(threshold)
        assert got.keys() <= want.keys() and {"adr", "eir", "precision", "f1", "adr_onset", "trail_detect"} <= got.keys()
        for k, v in got.items():
            assert v == pytest.approx(want[k], nan_ok=True), k
    matched = matched_metrics(at_half, at_half)
    rate = sum(labels) / len(labels)
    probs = torch.sigmoid(torch.tensor(logits))
    assert float((probs > matched["matched_threshold"]).float().mean()) == pytest.approx(rate, abs=1 / 40)
    assert matched["matched_adr"] == pytest.approx(at_half.at_threshold(matched["matched_threshold"])["adr"])
    assert matched_metrics(None, at_half) == {}
    one_class = EvalMetrics(["rgb", "lidar"])  # validation frames without a brake: no rate to match
    td0, links0 = _frames([0.0] * 4, logits[:4], *(f[:4] for f in flags))
    one_class.update(td0, torch.zeros(4, 2), links0)
    assert matched_metrics(one_class, at_half) == {}


def test_no_visibility_flags_no_visibility_metrics():
    td, links = _frames([1, 0], [5, -5], [0, 0], [0, 0], [1, 1])
    for m in ("rgb", "lidar"):
        del td[C.hazard_visible_key(m)]
    m = EvalMetrics(["rgb", "lidar"])
    m.update(td, torch.zeros(2, 2), links)
    assert not any(k.startswith("adr_") for k in m.compute())


def test_onset_metrics_on_crafted_trails():
    """The onset metrics: adr_onset, trail_detect and detect_lead by hand (k = 3 stored frames)."""
    from a2maml.metrics import onset_metrics

    # trail 0: episode at frames 2-6, the model fires from frame 4 (onset frames 2, 3, 4: 1 hit)
    # trail 1: two episodes (1-2, 5-7); the model fires at 0 only (a false alarm, 1 frame early)
    # trail 2: no brake (ignored by all three); trail 3: episode at 8-9, the model never fires
    # frames are given shuffled: order comes from (trail, frame)
    rows = ([(0, f, int(2 <= f <= 6), int(f >= 4)) for f in range(10)]
            + [(1, f, int(f in (1, 2, 5, 6, 7)), int(f == 0)) for f in range(10)]
            + [(2, f, 0, int(f == 3)) for f in range(10)]
            + [(3, f, int(f >= 8), 0) for f in range(10)])
    rows = [rows[i] for i in torch.randperm(len(rows), generator=torch.Generator().manual_seed(0)).tolist()]
    trail, frame, label, pred = (list(c) for c in zip(*rows))
    got = onset_metrics(trail, frame, label, pred)
    # onset frames: trail 0 {2,3,4} -> 1 hit; trail 1 {1,2} and {5,6,7} -> 0; trail 3 {8,9} -> 0: 1 of 10
    assert got["adr_onset"] == pytest.approx(1 / 10)
    # braking trails 0, 1, 3: trail 0 fires at 4 <= 2 + 3 (yes), trail 1 at 0 <= 1 + 3 (yes), trail 3 never
    assert got["trail_detect"] == pytest.approx(2 / 3)
    assert got["detect_lead"] == pytest.approx(((2 - 4) + (1 - 0)) / 2)
    nan = onset_metrics([0, 0], [0, 1], [0, 0], [1, 1])
    assert all(v != v for v in nan.values())  # no braking trail: NaN, not 0


def test_undefined_metrics_are_written_as_null_and_read_back_as_undefined(tmp_path):
    """json_metrics writes NaN/Inf as null (strict JSON, no NaN reported as a result); the report
    reads null as undefined and skips it in the seed means."""
    import json
    import math

    from a2maml.metrics import json_metrics, read_metrics

    text = json_metrics({"auroc": 0.75, "accept_rate_clean": float("nan"), "lead": float("inf"),
                         "nested": {"x": float("nan")}, "note": None, "list": [1.0, float("nan")]})
    back = json.loads(text)
    assert back == {"auroc": 0.75, "accept_rate_clean": None, "lead": None, "nested": {"x": None}, "note": None,
                    "list": [1.0, None]}
    read = read_metrics(text)
    assert math.isnan(read["accept_rate_clean"]) and read["note"] is None and read["auroc"] == 0.75



@pytest.mark.parametrize("labels, logits, undefined", [
    ([0, 0, 0], [5, -5, -5], {"adr", "f1", "auroc"}),        # no brake frame: recall, F1, AUROC undefined
    ([1, 1, 1], [5, -5, 5], {"auroc"}),                      # every frame brakes: AUROC undefined
    ([1, 0, 0], [-5, -5, -5], {"precision"}),                # nothing predicted as a brake
    ([1, 0, 1], [5, -5, -5], set()),                         # both classes, one predicted brake
])
def test_a_score_the_split_cannot_define_is_nan_not_zero(labels, logits, undefined):
    # torchmetrics returns 0 (with a UserWarning) for these; a 0 AUROC or ADR in metrics.json would
    # read as "the model is wrong on every frame", so they are NaN here and null in the file
    from a2maml.metrics import json_metrics, read_metrics
    import json

    td, links = _frames(labels, logits, [0] * 3, [0] * 3, [1] * 3)
    m = EvalMetrics(["rgb", "lidar"])
    m.update(td, torch.zeros(3, 2), links)
    out = m.compute()
    scores = ("adr", "eir", "precision", "f1", "auroc", "ece")
    assert {k for k in scores if math.isnan(out[k])} == undefined
    assert all(0.0 <= out[k] <= 1.0 for k in scores if k not in undefined)
    written = json.loads(json_metrics(out))
    assert {k for k in scores if written[k] is None} == undefined
    assert {k for k in scores if math.isnan(read_metrics(json_metrics(out))[k])} == undefined


def test_computing_metrics_of_no_frames_is_a_clear_error():
    with pytest.raises(ValueError, match="no frames"):
        EvalMetrics(["rgb", "lidar"]).compute()
