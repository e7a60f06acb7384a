"""The Where2comm-style baseline (a2maml/methods/where2comm.py): cells chosen by confidence x the
ego's request, a bitmask and the sent cells' values counted, per-cell attention over the senders."""
from __future__ import annotations

import math

import pytest
import torch

from a2maml import contract as C
from a2maml.testing import random_batch
from tests.conftest import build


def _model(*overrides):
    torch.manual_seed(0)
    return build("where2comm", overrides=list(overrides)).eval()


def _batch():
    td = random_batch(batch=4, height=24, width=24, points=128, seed=3, p_missing=0.0)
    td[C.AGENTS, "valid"][:] = True
    td[C.AGENTS, "in_range"][:] = True
    for m in C.MODALITIES:
        td.get(C.available_key(m))[:] = True
    return td


def test_the_cells_sent_are_those_where_confidence_times_request_exceeds_the_threshold():
    model = _model()
    spatial = next(s for s in model.pipeline.module if type(s).__name__ == "SpatialConfidenceFusion")
    c, h, w = model.layout["lidar"]
    td = _batch()
    with torch.no_grad():
        out = model(td.clone())
        f = out.get(C.feature_key("lidar")).view(4, -1, c, h, w)
        conf = torch.sigmoid(spatial.confidence(f.flatten(0, 1))).view(4, -1, h, w)
    want = ((conf[:, 1:] * (1 - conf[:, :1]) > spatial.threshold).flatten(2).float().mean(-1))
    share = out.get(C.select_key("lidar"))
    torch.testing.assert_close(share[:, 1:], want)
    assert (share[:, 0] == 1).all()  # the ego holds its own map
    # bytes: per collaborator, the sent cells' C values (float32) and a bitmask of the h x w cells, and the camera vector
    cells = want * h * w
    lidar = cells * c * 4 + (cells > 0).float() * math.ceil(h * w / 8)
    rgb = model.feature_sizes["rgb"] * 4
    torch.testing.assert_close(out.get(C.PACKAGE_BYTES)[:, 1:], lidar + rgb)


def test_a_threshold_no_cell_reaches_sends_no_map_and_the_fused_map_is_the_egos():
    model = _model("method.confidence_threshold=0.999")
    td = _batch()
    with torch.no_grad():
        out = model(td.clone())
    assert (out.get(C.select_key("lidar"))[:, 1:] == 0).all()
    torch.testing.assert_close(out.get(C.fused_key("lidar", C.FUSED_FEATURE)), out.get(C.feature_key("lidar"))[:, 0])
    assert (out.get(C.PACKAGE_BYTES)[:, 1:] == model.feature_sizes["rgb"] * 4).all()  # the camera vector only


def test_where2comm_needs_the_hazard_map_probe_for_its_confidence():
    with pytest.raises(ValueError, match=r"where2comm selects cells .*hazard_map_weight > 0"):
        build("where2comm", overrides=["method.hazard_map_weight=0"])
    with pytest.raises(ValueError, match="confidence_threshold must be in"):
        build("where2comm", overrides=["method.confidence_threshold=1.5"])


def test_the_byte_curve_sweeps_where2comms_confidence_threshold():
    from a2maml.byte_curve import evaluate_byte_curve

    class Eval:
        byte_curve, byte_curve_thresholds, byte_curve_budgets, byte_curve_bits = True, [0.0, 0.2, 0.999], [1], [8]

    model = _model()
    td = _batch()
    out = evaluate_byte_curve(model, td, td, None, torch.device("cpu"), Eval)
    sent = [out[f"curve_threshold{t:g}_bytes"] for t in (0.0, 0.2, 0.999)]
    assert sent == sorted(sent, reverse=True) and sent[0] > sent[-1]
    assert sent[-1] == pytest.approx(model.feature_sizes["rgb"] * 4 * 3)  # no cell: the camera vectors of 3 collaborators
    assert not any(k.startswith("curve_budget") or k.startswith("curve_bits") for k in out)  # no policy to budget, no f and u
    spatial = next(s for s in model.pipeline.module if type(s).__name__ == "SpatialConfidenceFusion")
    assert spatial.accept_threshold is None  # restored
