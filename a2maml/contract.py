"""The frame data contract: every key a frame TensorDict carries (see docs/data.md).

Every stage of every method reads and writes these named keys; nothing else
passes between stages. Keys are nested tuples; the group ``"agents"`` has batch
``[B, A]`` with the ego at agent index 0 and padded slots masked by ``VALID``.
"""
from __future__ import annotations

MODALITIES: tuple[str, ...] = ("rgb", "lidar")

AGENTS = "agents"

# inputs, per agent (batch [B, A])
RGB_PIXELS = (AGENTS, "rgb", "pixels")  # uint8 [B, A, 3, H, W]
RGB_AVAILABLE = (AGENTS, "rgb", "available")  # bool [B, A]
LIDAR_POINTS = (AGENTS, "lidar", "points")  # float32 [B, A, P, 3], sensor frame, metres
LIDAR_MASK = (AGENTS, "lidar", "mask")  # bool [B, A, P], True = real return
LIDAR_AVAILABLE = (AGENTS, "lidar", "available")  # bool [B, A]
VALID = (AGENTS, "valid")  # bool [B, A], slot holds a vehicle
IN_RANGE = (AGENTS, "in_range")  # bool [B, A], within communication range of the ego
POSE = (AGENTS, "pose")  # float32 [B, A, 3]: x, y (m), yaw (rad) in the ego frame
SPEED = (AGENTS, "speed")  # float32 [B, A], m/s
DELAY = (AGENTS, "delay")  # optional float32 [B, A], seconds of latency (absent = 0; V2X-ViT reads it)

# labels and ids (batch [B])
LABEL = "label"  # float32 [B], 1.0 = the expert brakes (accident-prone frame)
SCENARIO_ID = "scenario_id"  # int64 [B]
TRAIL_ID = "trail_id"  # int64 [B]
FRAME_ID = "frame_id"  # int64 [B], frame index inside its trail (the CARLA frame id for AutoCastSim data)
INDEX = "index"  # int64 [B], global index of the frame in its split (corruption key)

# diagnostics: ground truth that no model may read
HAZARD_PRESENT = "hazard_present"  # bool [B], a hazard actor causes the expert's brake
# optional float32 [B]: metres of the ego's path past the start of its next commit zone (negative
# before it; built-in simulator only). Kinematic balancing reads it (a2maml/data/balance.py).
ZONE_DISTANCE = "zone_distance"
# training only: a copy of the agents' sensor subtrees (batch [B, A], e.g. ("clean", "lidar",
# "points")) taken before the corruption; the target of the feature_nll uncertainty objective
CLEAN = "clean"


# outputs of the stages (batch [B] or [B, A]; docs/data.md "Keys the stages write")
LOGIT = "logit"  # float32 [B]: the brake logit of the prediction head
FUSED = "fused"
AGENT_EMBEDDING = (AGENTS, "embedding")  # float32 [B, A, E]: per-agent intermediate fusion (AgentEmbedding)
FUSED_EMBEDDING = (FUSED, "embedding")  # float32 [B, F]: what the head reads
# the accounting every method's forward writes last (a2maml/methods/base.py Method.forward)
PACKAGE_BYTES = (AGENTS, "package_bytes")  # float32 [B, A]: bytes the ego receives from each slot (ego 0)
LINK = (AGENTS, "link")  # bool [B, A]: collaborators the ego can talk to (valid, in range, not the ego)


def feature_key(modality: str) -> tuple[str, str, str]:
    """float32 [B, A, D]: the Gaussian encoder's mean f (Eq. 2)."""
    return (AGENTS, modality, "feature")


def log_var_key(modality: str) -> tuple[str, str, str]:
    """float32 [B, A, D] (or a map): the encoder's log-variance u (Eq. 2)."""
    return (AGENTS, modality, "log_var")


def rho_key(modality: str) -> tuple[str, str, str]:
    """float32 [B, A]: the uncertainty token rho, the global mean of u (Sec. 3.2)."""
    return (AGENTS, modality, "rho")


def select_key(modality: str) -> tuple[str, str, str]:
    """float32 [B, A]: 1 = that agent's modality is accepted (Eq. 3-5; the ego's own is always 1)."""
    return (AGENTS, modality, "select")


def accept_prob_key(modality: str) -> tuple[str, str, str]:
    """float32 [B, A]: the policy's acceptance probability (Eq. 3)."""
    return (AGENTS, modality, "accept_prob")


# the leaves of an aggregation's output per modality (Eq. 6-7): f_m [B, D], its log-variance [B, D]
# (Bayesian fusion only) and whether any selected agent provided the modality [B] bool
FUSED_FEATURE, FUSED_LOG_VAR, FUSED_PRESENT = "feature", "log_var", "present"


def fused_key(modality: str, leaf: str) -> tuple[str, str, str]:
    """The aggregation's output of one modality: leaf FUSED_FEATURE | FUSED_LOG_VAR | FUSED_PRESENT."""
    if leaf not in (FUSED_FEATURE, FUSED_LOG_VAR, FUSED_PRESENT):
        raise KeyError(f"fused outputs have the leaves {FUSED_FEATURE!r}, {FUSED_LOG_VAR!r}, {FUSED_PRESENT!r}; got {leaf!r}")
    return (FUSED, modality, leaf)


def available_key(modality: str) -> tuple[str, str, str]:
    return (AGENTS, modality, "available")


def hazard_visible_key(modality: str) -> tuple[str, str, str]:
    """bool [B, A]: the hazard actor is hit by that agent's sensor (diagnostic)."""
    return (AGENTS, modality, "hazard_visible")


# diagnostic, bool [B, A, P]: the LiDAR return hit the hazard actor (built-in simulator only; the
# target of the hazard map loss, method.hazard_map_weight; corruption masks returns, never moves them)
LIDAR_HAZARD_HIT = (AGENTS, "lidar", "hazard_hit")


def corrupted_key(modality: str) -> tuple[str, str, str]:
    """bool [B, A]: ground-truth corruption flag written by the corruption stage (diagnostic)."""
    return (AGENTS, modality, "corrupted")


def corruption_type_key(modality: str) -> tuple[str, str, str]:
    """int8 [B, A]: which corruption was applied (-1 = none), see a2maml.data.corruption."""
    return (AGENTS, modality, "corruption_type")


# diagnostic, int8 [B, A]: the fault of each collaborator's message (-1 = none, else the index in
# a2maml.data.messages.MESSAGE_FAULT_TYPES, then CONTENT_FAULT_TYPES: 2 stale, 3 replay, 4 latency);
# written only where message faults are applied
MESSAGE_FAULT = (AGENTS, "message_fault")


def feature_error_key(modality: str) -> tuple[str, str, str]:
    """float32 [B, A]: how far the corruption moved the source's feature, mean over D of
    (f - f_clean)^2 / spread (training only: feature_nll writes it, the selection supervision of
    ``method.selection_target=feature_error`` reads it; never a model input)."""
    return (AGENTS, modality, "feature_error")


# Keys a model must never read (tests check the method graphs against this).
DIAGNOSTIC_PREFIXES = ("hazard_visible", "hazard_hit", "corrupted", "corruption_type", "feature_error", "message_fault")
DIAGNOSTIC_ROOT_KEYS = (LABEL, HAZARD_PRESENT, ZONE_DISTANCE, CLEAN)
