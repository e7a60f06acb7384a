"""Who drives the ego while a trail is recorded (the behaviour policy).

The expert labels every frame from the state of the world (``info["expert_brake"]``),
but it does not have to be the one driving. If it were, the ego's own speed would carry
its label: once the expert brakes, the ego slows down, and every model reads the ego's
speed (measured: with the expert driving every trail, the ego's speed alone ranks the
labels at AUROC 0.86). So, as imitation-learning data collection does (DAgger-style: the learner's
or a random policy drives, the expert labels), a trail is driven either by the expert
(a share ``expert_share`` of the trails, so the benchmark keeps the expert's own
trajectories with their near-misses) or by a random segment policy that ignores the
expert: segments of ``segment_min..segment_max`` frames, each braking with probability
``brake_prob``, otherwise accelerating toward the trail's target speed. A random
policy may collide; the frames before the collision are kept as valid samples.

Deterministic: the choice and the schedule depend only on the trail seed and the config
(their own random stream, so they do not perturb the trail's layout).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_STREAM = 0xBE4A  # a random stream apart from the trail layout's, from the same trail seed


@dataclass
class BehaviourConfig:
    """The behaviour policy of data generation (docs/simulator.md, "Behaviour policy")."""

    expert_share: float = 0.3  # fraction of trails the expert drives (1.0 = every trail)
    brake_prob: float = 0.3  # random policy: probability that a segment brakes
    segment_min: int = 3  # random policy: shortest segment (frames)
    segment_max: int = 8  # random policy: longest segment (frames)

    def validate(self) -> "BehaviourConfig":
        for name in ("expert_share", "brake_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SimConfig.behaviour.{name}: must lie in [0, 1], got {v!r}")
        for name in ("segment_min", "segment_max"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"SimConfig.behaviour.{name}: must be an integer >= 1, got {v!r}")
        if self.segment_min > self.segment_max:
            raise ValueError(f"SimConfig.behaviour.segment_min ({self.segment_min}) must be <= "
                             f"segment_max ({self.segment_max})")
        return self


class BehaviourPolicy:
    """The ego's driver for one trail: ``act(frame, expert_brake)`` -> 0/1 (1 = brake)."""

    def __init__(self, cfg: BehaviourConfig, trail_seed: int, episode_length: int):
        rng = np.random.default_rng([int(trail_seed), _STREAM])
        self.expert_drives = bool(rng.random() < cfg.expert_share)
        schedule: list[int] = []
        while len(schedule) < episode_length:
            brake = int(rng.random() < cfg.brake_prob)
            schedule += [brake] * int(rng.integers(cfg.segment_min, cfg.segment_max + 1))
        self.schedule = np.array(schedule[:episode_length], np.int64)

    def act(self, frame: int, expert_brake: int) -> int:
        if self.expert_drives:
            return int(expert_brake)
        return int(self.schedule[min(int(frame), len(self.schedule) - 1)])
