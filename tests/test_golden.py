"""Every method's forward pass, losses and package size on a fixed batch equal the pinned
golden values (tests/golden_forward.py): a refactor that changes behaviour fails here."""
from __future__ import annotations

import json

import pytest

from tests.golden_forward import GOLDEN, cases, golden_outputs

PINNED = json.loads(GOLDEN.read_text())


def test_every_registered_method_is_pinned():
    assert sorted(PINNED) == sorted(cases()), "new method: run python -m tests.golden_forward and commit the file"


@pytest.mark.parametrize("method", sorted(PINNED))
def test_forward_pass_losses_and_package_equal_the_golden_values(method):
    got, want = golden_outputs(*cases()[method]), PINNED[method]
    assert got["logits"] == pytest.approx(want["logits"], abs=2e-6)
    assert sorted(got["losses"]) == sorted(want["losses"])
    # the hazard map loss is a mean over every cell of every map: its float32 reduction rounds by up to
    # 1e-5 with the thread layout (one thread per pytest-xdist worker against two); a 0.1 % change of it
    # is 20x this tolerance. The other losses reduce over a few values and stay within 2e-6.
    for key, value in want["losses"].items():
        tolerance = {"rel": 5e-5} if key == "loss_hazard_map" else {"abs": 2e-6}
        assert got["losses"][key] == pytest.approx(value, **tolerance), key
    assert got["package_bytes"] == want["package_bytes"]
    assert sorted(got["intermediates"]) == sorted(want["intermediates"])
    for key, (total, mean_abs) in want["intermediates"].items():
        assert got["intermediates"][key] == pytest.approx([total, mean_abs], rel=1e-5, abs=2e-4), key
