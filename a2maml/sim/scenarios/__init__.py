"""The three AutoCastSim-style scenarios: overtaking, left turn, red-light violation.

``base`` holds what they share and the registry; each family registers its scenarios on import
(``overtaking``, ``intersection``), so a new scenario is one module with a ``@register_scenario``
class carrying its name, id, title and Gymnasium id.
"""
from __future__ import annotations

from .base import (EXTRA_COMMIT, HAZARD_MODES, LANE, SCENARIOS, SLOT_WINDOW, Builder, Lane, Scenario, Trail,
                   check_config, register_scenario, scenario_class)
from . import overtaking, intersection  # noqa: F401,E402  (registration, in table order)

__all__ = ["SCENARIOS", "Scenario", "Trail", "Builder", "Lane", "HAZARD_MODES", "EXTRA_COMMIT", "LANE",
           "SLOT_WINDOW", "register_scenario", "scenario_class", "check_config"]
