"""Compatibility with published runs: what an older run's config.yaml lacks or spells otherwise.

Kept out of the main path so that the fingerprint and the model builder read today's config;
each table here names a change of the config and the value that reproduces the runs made
before it.
"""
from __future__ import annotations

from omegaconf import OmegaConf

# Keys added after runs were published, with the value that reproduces those runs: at that value a
# key is left out of the fingerprint, so earlier runs (whose config.yaml lacks it) keep theirs and
# skip_done / resume / evaluation still find them; any other value is a different result.
PUBLISHED_DEFAULTS = {
    "method.selection_supervision": 0.0, "method.clean_pass_norm": "own", "encoder.rgb.u_stats": False,
    "encoder.rgb.u_hidden": 0, "method.selection_supervision_balanced": False,
    "method.clean_pass_sources": "all", "method.selection_target": "corrupted",
    "method.selection_error_threshold": 1.0, "method.train_budget": False,
    "method.train_budget_share": 1.0, "method.uncertainty_beta": 0.0,
    "corruption.message_p": 0.0,  # 0: no message is faulted (the message fault fields are then left out too)
    "corruption.severities": [1, 2, 3, 4, 5],  # the fault library's severities (the paper's types ignore them)
    "corruption.train_noise_std": None, "corruption.train_blur_length": None, "corruption.train_drop_fraction": None,
    "scenario.sim.lookout": False, "scenario.sim.lookout_always": False, "method.hazard_map_weight": 0.0,
    "encoder.dropout": 0.0,
}


def drop_published_defaults(config: dict) -> None:
    """Remove from a resolved config (a plain dict, changed in place) every key of
    ``PUBLISHED_DEFAULTS`` that holds its published value."""
    for dotted, unchanged in PUBLISHED_DEFAULTS.items():
        *path, leaf = dotted.split(".")
        node = config
        for name in path:
            node = node.get(name) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf in node and node[leaf] == unchanged:
            del node[leaf]


# the flat encoder keys of runs made before the per-modality encoder groups -> encoder.<modality>
_LEGACY_RGB = {"rgb_backbone": "backbone", "rgb_widths": "widths", "rgb_weights_path": "weights_path"}
_LEGACY_LIDAR = {"lidar_backbone": "backbone", "lidar_ego_frame": "ego_frame", "point_scale": "point_scale",
                 "lidar_max_points": "max_points", "lidar_ground_z": "ground_z", "lidar_points": "points",
                 "lidar_k": "k", "lidar_bev_extent": "extent", "lidar_bev_cell": "cell",
                 "lidar_bev_strides": "strides", "lidar_bev_channels": "channels"}


def legacy_encoder(node):
    """A stored run's encoder node in today's form: an older config.yaml had every modality's
    settings as flat keys (``rgb_backbone``, ``lidar_bev_widths``, ...). The stored file and its
    fingerprint stay as they are; only the model is built from the converted node."""
    if "rgb_backbone" not in node and "lidar_backbone" not in node:
        return node
    old = OmegaConf.to_container(node, resolve=True)
    new = {k: old[k] for k in ("modalities", "feature_dim", "log_var_bound", "norm") if k in old}
    new["rgb"] = {v: old[k] for k, v in _LEGACY_RGB.items() if k in old}
    new["lidar"] = {v: old[k] for k, v in _LEGACY_LIDAR.items() if k in old}
    bev = old.get("lidar_backbone") == "bev"  # one ``widths`` per backbone now
    new["lidar"]["widths"] = old.get("lidar_bev_widths" if bev else "lidar_widths")
    if new["rgb"].get("backbone") == "resnet18":
        new["rgb"].pop("widths", None)
    return OmegaConf.create(new)


def with_eval_group(cfg, eval_schema):
    """A stored config.yaml from before the ``eval`` group, given the group's defaults."""
    if "eval" not in cfg:
        cfg.eval = OmegaConf.structured(eval_schema)
    return cfg
