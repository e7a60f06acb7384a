"""What the report lays out: the scenarios and methods of the paper's tables, their titles, the
paper's own numbers, and the metric keys the report reads from the runs."""
from __future__ import annotations

import re

from a2maml.closed_loop.driver import POLICIES as DRIVE_POLICIES
from a2maml.data.controls import CONTROL_PREFIX
from a2maml.metrics import MATCHED_PREFIX
from a2maml.models.stages import BUDGET_RANKS
from a2maml.sim.scenarios import SCENARIOS as SCENARIO_CLASSES


SCENARIOS = list(SCENARIO_CLASSES)  # the tables' column order: the registry's


SCENARIO_TITLES = {name: cls.title for name, cls in SCENARIO_CLASSES.items()}

TABLE1 = ["single_agent", "v2vnet", "who2com", "when2com", "v2x_vit", "a2maml", "blind"]

# Controls, not competitors: in the tables, never in the paper's claims (which compare the paper's methods).
CONTROL_METHODS = ("blind",)

PAPER_TABLE1 = [m for m in TABLE1 if m not in CONTROL_METHODS]

# The sensor-blind controls' metrics (a2maml/data/controls.py): <prefix>_<metric>
CONTROL_METRICS = [f"{prefix}_{metric}" for prefix in CONTROL_PREFIX.values() for metric in ("auroc", "adr")]

# The metadata control (a2maml/data/metadata_control.py): trees on the non-sensor inputs, one value
# per dataset; the fleet's inputs, the ego's alone, and the fleet's with the frame index (no model reads it)
METADATA_METRICS = ["metadata_fleet_auroc", "metadata_ego_auroc", "metadata_fleet_frame_auroc"]
METADATA_TITLES = {"metadata_fleet": "Metadata trees (fleet)", "metadata_ego": "Metadata trees (ego only)",
                   "metadata_fleet_frame": "Metadata trees (fleet + frame index)"}

TABLE2 = ["a2maml", "a2maml_wo_selection", "a2maml_wo_bayesian", "a2maml_wo_both"]

# Diagnostics that read ground truth (a2maml.methods.ORACLE_METHODS): shown as upper bounds, never ranked
ORACLES = ["a2maml_oracle"]
# baselines and variants beyond the paper's tables, shown in the per-p tables where a sweep has them
BEYOND_PAPER = ["where2comm", "a2maml_budget"]

# the uncertainty token's separation of corrupted from clean collaborator sensors (a2maml/metrics.py)
RHO_METRICS = ["rho_auroc_rgb", "rho_auroc_rgb_gaussian_noise", "rho_auroc_rgb_motion_blur", "rho_auroc_rgb_blackout",
               "rho_auroc_lidar", "rho_auroc_lidar_ray_drop", "rho_auroc_lidar_blackout"]


DRIVE_RULE = "drive_threshold_rule"  # a run's eval.drive_threshold, from its drive.json

# Closed loop (a2maml/closed_loop/driver.py, docs/closed_loop.md): drive.json's <policy>_<metric>
DRIVE_METRICS = ("collision_rate", "success_rate", "goal_rate", "progress", "false_brake_rate", "brake_margin")


DRIVE_KEYS = [f"{pol}_{m}" for pol in DRIVE_POLICIES for m in DRIVE_METRICS]


ONSET_METRICS = ["adr_onset", "trail_detect", "detect_lead"]

# ADR again at the validation-matched brake rate (a2maml/evaluation.py evaluate_matched): equal brake
# rates for every method, so the column compares detection, not where the head's 0.5 sits
MATCHED_METRICS = [f"{MATCHED_PREFIX}_adr", f"{MATCHED_PREFIX}_adr_onset"]

# eval.budgets (a2maml/evaluation.py evaluate_budgets): budget<K>_<rank>_<metric>
BUDGET_KEY = re.compile(rf"budget(\d+)_({'|'.join(BUDGET_RANKS)})_(auroc|adr|package_size_kib)")

# eval.pose_errors (a2maml/evaluation.py evaluate_pose_errors): pose_error<sigma>_<metric>
POSE_ERROR_KEY = re.compile(r"pose_error([0-9.e+-]+)_(auroc|adr|accept_rate_message_fault)")

# Coopernaut (Cui et al., CVPR 2022, project page), CARLA closed loop, success / collision %:
# their world, not ours: a reference for the size of a collaboration gain, never a comparison
COOPERNAUT = {"Coopernaut's no-V2V": {"overtaking": (45, 36), "left_turn": (40, 56), "red_light": (47, 51)},
              "Coopernaut's voxel-GNN V2VNet": {"overtaking": (70, 16), "left_turn": (54, 33), "red_light": (64, 35)},
              "Coopernaut": {"overtaking": (91, 4.5), "left_turn": (81, 18), "red_light": (81, 18)}}


TITLES = {"single_agent": "Single-Agent", "v2vnet": "V2VNet", "who2com": "Who2com", "when2com": "When2com",
          "v2x_vit": "V2X-ViT", "where2comm": "Where2comm", "a2maml": "A2MAML", "a2maml_wo_selection": "w/o Active selection",
          "a2maml_wo_bayesian": "w/o Bayesian fusion", "a2maml_wo_both": "w/o both", "blind": "Sensor-blind",
          "a2maml_budget": "A2MAML, trained under budgets",
          "a2maml_oracle": "Oracle selection (diagnostic: reads the corruption flags)"}

# The paper's numbers (%, mean over 4 seeds), Tables 1 and 2: (ADR, EIR) per scenario, and PS (KB).
PAPER = {
    "single_agent": {"overtaking": (64.4, 67.2), "left_turn": (40.1, 57.4), "red_light": (39.5, 58.8), "ps": None},
    "v2vnet": {"overtaking": (66.8, 69.1), "left_turn": (42.5, 58.2), "red_light": (41.2, 61.5), "ps": 4.0},
    "who2com": {"overtaking": (67.2, 70.5), "left_turn": (44.3, 62.1), "red_light": (42.8, 63.2), "ps": 2.5},
    "when2com": {"overtaking": (68.1, 71.2), "left_turn": (45.0, 63.5), "red_light": (43.5, 64.8), "ps": 2.2},
    "v2x_vit": {"overtaking": (69.5, 72.8), "left_turn": (47.1, 64.8), "red_light": (44.1, 66.1), "ps": 4.2},
    "a2maml": {"overtaking": (81.4, 78.2), "left_turn": (58.8, 72.4), "red_light": (57.2, 74.1), "ps": 2.0},
    "a2maml_wo_selection": {"overtaking": (78.8, 75.1), "left_turn": (56.1, 70.2), "red_light": (54.8, 71.9)},
    "a2maml_wo_bayesian": {"overtaking": (72.5, 71.0), "left_turn": (49.4, 65.5), "red_light": (48.1, 67.2)},
    "a2maml_wo_both": {"overtaking": (65.8, 67.5), "left_turn": (41.5, 59.4), "red_light": (40.2, 60.8)},
}
