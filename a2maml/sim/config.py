"""Configuration dataclasses for the built-in driving simulator.

All fields have CPU-friendly defaults; the paper-scale settings (224x224 camera, 30 background
vehicles) are the Hydra preset conf/preset/paper.yaml.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from .behaviour import BehaviourConfig

EXPERT_KNOWS = ("fleet", "all")


@dataclass
class CameraConfig:
    """Front pinhole RGB camera (square pixels, level with the ground)."""

    height: int = 48
    width: int = 48
    fov_deg: float = 90.0  # horizontal field of view


@dataclass
class LidarConfig:
    """Roof-mounted spinning LiDAR: ``channels`` x ``azimuth_steps`` rays."""

    channels: int = 16
    azimuth_steps: int = 64
    max_range: float = 60.0
    fov_up_deg: float = 5.0
    fov_down_deg: float = -25.0

    @property
    def num_points(self) -> int:
        return self.channels * self.azimuth_steps


@dataclass
class SimConfig:
    """Scenario-independent simulator settings (see docs/simulator.md)."""

    num_background: int = 4  # extra vehicles on the scenario's lanes (paper: 30)
    min_collaborators: int = 1
    max_collaborators: int = 3  # also fixes the agent slot count A = 1 + max_collaborators
    comm_range: float = 150.0  # metres
    episode_length: int = 40  # observations per trail (frames 0 .. episode_length-1)
    dt: float = 0.1  # seconds per frame
    # fraction of trails whose hazard is on a conflicting course; the others have a harmless
    # one or none, half and half. At 0.75 (3 trails in 4 conflicting), being near the conflict
    # zone alone predicts the label (sensor-blind AUROC 0.75-0.84 on the behaviour-policy data),
    # so the sensors are not needed
    hazard_prob: float = 0.5
    p_missing_rgb: float = 0.25  # per collaborator; never together with a missing LiDAR
    p_missing_lidar: float = 0.25
    expert_horizon: float = 3.0  # seconds the expert looks ahead
    # what the expert reacts to: "all" = the whole scene, omniscient (the default);
    # "fleet" = only vehicles some connected agent's sensor has seen so far in the trail.
    # With fleet labels, where the collaborators stand tells when a brake is possible at all:
    # the sensor-blind control scores 0.765 test AUROC in left turn, above the single agent
    # (0.684); with all, 0.61 vs 0.70 (docs/simulator.md)
    expert_knows: str = "all"
    # who drives the ego while recording (the expert labels every frame either way):
    # the expert on a share of trails, a random segment policy on the rest (behaviour.py)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    # data generation keeps every k-th frame of a trail (the simulator still steps at dt):
    # consecutive frames at 10 Hz are near copies, so at the same number of stored frames
    # k times more trails give k times more distinct scenes to learn perception from
    record_every: int = 1
    # metres added to every scenario's ego start distance before its commit zone (scenarios.START):
    # 0 = trails start near the zone (sensors see the hazard early; some braking trails brake
    # from frame 0); 13 = every onset inside the trail, but position then predicts the label
    # better (sensor-blind control 0.67-0.72 vs 0.56; docs/simulator.md)
    start_extra: float = 0.0
    # the scenario's lookout collaborator slot, where it has one (left turn: a car that has crossed
    # the box northbound, 35-80 m up the road, whose sensors see the hazard's approach that the
    # truck and the buildings hide from everyone else). Off by default: in a probe it raised
    # the left-turn collaboration gain only from about 0 to +0.015 (docs/simulator.md)
    lookout: bool = False
    # the lookout fills one of the trail's collaborator places in every trail, before the random
    # slots (needs lookout=true): with it only a candidate, it is present in about 2 trails in 5
    lookout_always: bool = False
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)

    @property
    def num_agents(self) -> int:
        return 1 + self.max_collaborators

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "SimConfig":
        """Build from a (possibly nested, possibly partial) dict, e.g. a Hydra node."""
        d = dict(d or {})
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"SimConfig: unknown field(s) {sorted(unknown)}; valid: {sorted(names)}")
        cam = d.pop("camera", None)
        lid = d.pop("lidar", None)
        beh = d.pop("behaviour", None)
        cfg = cls(**d)
        if beh is not None:
            cfg.behaviour = beh if isinstance(beh, BehaviourConfig) else BehaviourConfig(**dict(beh))
        if cam is not None:
            cfg.camera = cam if isinstance(cam, CameraConfig) else CameraConfig(**dict(cam))
        if lid is not None:
            cfg.lidar = lid if isinstance(lid, LidarConfig) else LidarConfig(**dict(lid))
        return cfg

    def validate(self) -> "SimConfig":
        """Raise ``ValueError`` naming the offending field for impossible settings (what depends on
        the scenario, its capacity for collaborators, is ``a2maml.sim.scenarios.check_config``)."""

        def bad(name: str, msg: str) -> None:
            raise ValueError(f"SimConfig.{name}: {msg}")

        for name in ("num_background", "min_collaborators", "max_collaborators"):
            v = getattr(self, name)
            if not isinstance(v, (int,)) or isinstance(v, bool) or v < 0:
                bad(name, f"must be a non-negative integer, got {v!r}")
        if self.min_collaborators > self.max_collaborators:
            bad("min_collaborators", f"({self.min_collaborators}) must be <= max_collaborators ({self.max_collaborators})")
        if not 0.0 <= self.start_extra <= 200.0:
            bad("start_extra", f"must lie in [0, 200] metres, got {self.start_extra!r}")
        for name in ("comm_range", "dt", "expert_horizon"):
            v = getattr(self, name)
            if not v > 0:
                bad(name, f"must be > 0, got {v!r}")
        if not isinstance(self.episode_length, int) or self.episode_length < 2:  # 1 step = 2 frames
            bad("episode_length", f"must be an integer >= 2 (a trail is a reset and at least one step), "
                f"got {self.episode_length!r}")
        if not isinstance(self.record_every, int) or isinstance(self.record_every, bool) or self.record_every < 1:
            bad("record_every", f"must be an integer >= 1, got {self.record_every!r}")
        for name in ("lookout", "lookout_always"):
            if not isinstance(getattr(self, name), bool):
                bad(name, f"must be true or false, got {getattr(self, name)!r}")
        if self.lookout_always and not self.lookout:
            bad("lookout_always", "needs lookout=true (the slot it fills first)")
        if self.expert_knows not in EXPERT_KNOWS:
            bad("expert_knows", f"must be one of {EXPERT_KNOWS}, got {self.expert_knows!r}")
        for name in ("hazard_prob", "p_missing_rgb", "p_missing_lidar"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                bad(name, f"must lie in [0, 1], got {v!r}")
        if self.p_missing_rgb + self.p_missing_lidar > 1.0:
            bad(
                "p_missing_rgb",
                f"p_missing_rgb + p_missing_lidar = {self.p_missing_rgb + self.p_missing_lidar} > 1: "
                "a collaborator never lacks both sensors, so the two events must fit in one draw",
            )
        self.behaviour.validate()
        c, l = self.camera, self.lidar
        for name, v in (("camera.height", c.height), ("camera.width", c.width),
                        ("lidar.channels", l.channels), ("lidar.azimuth_steps", l.azimuth_steps)):
            if not isinstance(v, int) or v < 1:
                bad(name, f"must be a positive integer, got {v!r}")
        if not 0.0 < c.fov_deg < 180.0:
            bad("camera.fov_deg", f"must lie in (0, 180), got {c.fov_deg!r}")
        if not l.max_range > 0:
            bad("lidar.max_range", f"must be > 0, got {l.max_range!r}")
        if not -90.0 < l.fov_down_deg <= l.fov_up_deg < 90.0:
            bad("lidar.fov_down_deg", f"need -90 < fov_down_deg <= fov_up_deg < 90, got "
                f"({l.fov_down_deg}, {l.fov_up_deg})")
        return self
