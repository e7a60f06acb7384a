"""What the main job prints: the test metrics beside every sensor-blind control it measured."""
from __future__ import annotations

from trainers.cli import format_controls


def test_the_controls_table_shows_each_control_and_the_metadata_trees():
    metrics = {"auroc": 0.84, "adr": 0.8, "eir": 0.7, "sensors_none_auroc": 0.59, "sensors_none_adr": 0.3,
               "sensors_none_eir": 0.6, "metadata_fleet_auroc": 0.699, "metadata_ego_auroc": 0.574}
    text = format_controls(metrics, "controls")
    assert "| sensors | 0.840 | 0.800 | 0.700 |" in text and "| none | 0.590 | 0.300 | 0.600 |" in text
    assert "| metadata trees (fleet) | 0.699 | – | – |" in text and "| metadata trees (ego) | 0.574 | – | – |" in text
    assert "metadata" not in format_controls({"auroc": 0.8, "adr": 0.7, "eir": 0.6}, "controls")
