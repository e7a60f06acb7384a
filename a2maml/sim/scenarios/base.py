"""What every scenario shares: the trail, the actor builder, the ``Scenario`` base class and the
registry of scenarios (``SCENARIOS``, filled by ``register_scenario`` in one module per family).

Each scenario owns fixed road geometry (ground texture, lane paths) and
samples a randomised *trail* from a ``np.random.Generator``: actor types and
sizes, initial positions and speeds, hazard timing, collaborators and their
sensors, background traffic. Coordinates: x east, y north, metres; traffic
drives on the right. Layout numbers are documented in docs/simulator.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..actors import BACKGROUND, COLLABORATOR, Actor, nominal_s, overlaps, sample_vehicle
from ..config import SimConfig
from ..geometry import Path
from ..ground import SIDEWALK, GroundMap, Painter
from ..kernels import active

LANE = 3.5  # lane width (m)
EXTRA_COMMIT = 6.0  # max seconds the expert extends its horizon to clear a commit zone
# a collaborator in the hazard's lane passes the conflict point this many seconds
# after the ego would (negative: before); retried while it conflicts with the ego
SLOT_WINDOW = (-6.0, 8.0)
HAZARD_MODES = ("conflict", "harmless", "none")


@dataclass
class Trail:
    """One randomised instantiation of a scenario."""

    actors: list[Actor]  # index 0 is the ego
    collaborators: list[int]  # actor indices, nearest to the ego first
    hazard: int  # actor index of the hazard, -1 if the trail has none
    hazard_present: bool  # the hazard is on a conflicting course with the (never braking) ego
    ego_target_speed: float
    zones: list[tuple[float, float]]  # commit zones along the ego path (arc length)
    mode: str = "conflict"  # how the hazard was drawn: "conflict", "harmless" or "none" (diagnostic)


@dataclass
class Lane:
    """A background-traffic lane segment: vehicles start with s in [s_lo, s_hi]."""

    path: Path
    s_lo: float
    s_hi: float
    speed: tuple[float, float]
    kinds: tuple[str, ...] = ("sedan", "sedan", "suv", "van", "truck")



class Builder:
    """Places actors of one trail, rejecting any that would overlap others or
    put the (never braking) ego on a collision course by accident."""

    def __init__(self, rng: np.random.Generator, cfg: SimConfig):
        self.rng, self.cfg = rng, cfg
        n = cfg.episode_length + int(round((cfg.expert_horizon + EXTRA_COMMIT) / cfg.dt))
        self.t = np.arange(n + 1) * cfg.dt
        self.actors: list[Actor] = []
        self.poses: list[tuple] = []
        self._others = None  # the placed non-ego actors' poses and sizes stacked (clear_of_others)

    def set_ego(self, ego: Actor, v_target: float) -> None:
        self.actors.insert(0, ego)
        self._others = None
        s = nominal_s(ego.s0, ego.speed, v_target, len(self.t) - 1, self.cfg.dt)
        self.ego_s = s
        self.ego_nominal = ego.path.pose(s)
        self.ego_stopped = ego.path.pose(np.full_like(s, ego.s0))
        self.poses.insert(0, self.ego_nominal)

    @property
    def ego(self) -> Actor:
        return self.actors[0]

    def ego_time_at(self, s: float) -> float:
        """When the never-braking ego reaches arc length ``s`` (inf if not within the window)."""
        if s > self.ego_s[-1]:
            return np.inf
        return float(np.interp(s, self.ego_s, self.t))

    def conflict_with_ego(self, a: Actor) -> bool:
        p = a.traj(self.t)
        dims_e, dims_a = (self.ego.length, self.ego.width), (a.length, a.width)
        return (overlaps(self.ego_nominal, dims_e, p, dims_a, speed_b=a.speed)
                or overlaps(self.ego_stopped, dims_e, p, dims_a))

    def clear_of_others(self, a: Actor) -> bool:
        """No overlap (1 m gap lengthwise) with any placed non-ego actor during the window."""
        p = a.traj(self.t)
        if active() == "numba":  # one compiled test against every placed actor at once: the same answer
            if len(self.actors) < 2:
                return True
            if self._others is None:
                others = self.actors[1:]
                self._others = ([np.stack([pb[k] for pb in self.poses[1:]]) for k in range(3)],
                                tuple(np.array([getattr(b, k) for b in others])[:, None] for k in ("length", "width")))
            pb, dims = self._others
            return not overlaps(p, (a.length, a.width), pb, dims, lon=0.75, lat=0.1)
        for b, pb in zip(self.actors[1:], self.poses[1:]):
            if overlaps(p, (a.length, a.width), pb, (b.length, b.width), lon=0.75, lat=0.1):
                return False
        return True

    def add(self, a: Actor) -> int:
        self.actors.append(a)
        self.poses.append(a.traj(self.t))
        self._others = None
        return len(self.actors) - 1

    def try_add(self, a: Actor) -> int | None:
        """Add ``a`` unless it would conflict with the never-braking ego or overlap another actor."""
        if not self.conflict_with_ego(a) and self.clear_of_others(a):
            return self.add(a)
        return None

    def remove_last(self) -> None:
        self.actors.pop()
        self.poses.pop()
        self._others = None

    def kind(self, kinds, p=None) -> str:
        return str(kinds[self.rng.choice(len(kinds), p=p)])


class Scenario:
    """Base class: subclasses define roads (``paint``), lanes and ``layout``."""

    name = ""  # the config name (scenario=<name>)
    id = -1  # the scenario id stored with every frame (contract key scenario_id)
    title = ""  # as in the paper's tables
    env_id = ""  # the Gymnasium id (a2maml.sim.env.register_envs)
    # metres between the ego's start and where its commit zone begins (SimConfig.start_extra moves
    # both ends back: 13 m puts every braking trail's onset inside the trail, at the price of a
    # stronger position prior; docs/simulator.md)
    start = (15.0, 40.0)
    capacity = 4  # collaborator slots the scenario can fill
    bounds = (-130.0, 130.0, -130.0, 130.0)
    offroad = SIDEWALK
    res = 0.25
    _ground_cache: dict[str, GroundMap] = {}

    def ground(self) -> GroundMap:
        if self.name not in Scenario._ground_cache:
            p = Painter(self.bounds, self.res, self.offroad)
            self.paint(p)
            Scenario._ground_cache[self.name] = p.ground()
        return Scenario._ground_cache[self.name]

    def paint(self, p: Painter) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, cfg: SimConfig, mode: str | None = None) -> Trail:
        """Draw one trail. All randomness comes from ``rng``.

        Order matters for the benchmark: the collaborators are placed
        *before* the hazard, by slots that do not know the trail's hazard mode, so
        that what they broadcast (pose, speed, which slots exist) has the same
        distribution in trails with a conflicting hazard, a harmless one or none.
        The hazard is then placed clear of them. ``mode`` forces the hazard mode
        (tests); the random stream is the same either way, so a trail drawn with
        another mode differs in its hazard only.
        """
        b = Builder(rng, cfg)
        # hazard_prob of trails get a conflicting hazard; of the rest, half a harmless one
        u, v = rng.random(2)
        drawn = "conflict" if u < cfg.hazard_prob else ("harmless" if v < 0.5 else "none")
        mode = drawn if mode is None else mode
        if mode not in HAZARD_MODES:
            raise ValueError(f"unknown hazard mode {mode!r}; choose from {HAZARD_MODES}")
        place_hazard, zones, slots, lanes = self.layout(b)
        # collaborators: random slots, each retried a few times
        n_c = int(rng.integers(cfg.min_collaborators, cfg.max_collaborators + 1))
        collabs: list[int] = []
        # a slot marked ``always`` (e.g. the left turn's lookout with lookout_always) is tried first;
        # the permutation is drawn either way, so without one every trail is the one drawn before
        always = [i for i, fn in enumerate(slots) if getattr(fn, "always", False)]
        for _ in range(3):  # passes over the slots, in case some fail
            drawn_order = rng.permutation(len(slots))
            for slot in always + [int(i) for i in drawn_order if i not in always]:
                if len(collabs) >= n_c:
                    break
                fn = slots[slot]
                if fn is None:
                    continue
                for _try in range(8):
                    got = fn()
                    if got is None:
                        continue
                    new = not isinstance(got, int)
                    idx = b.try_add(got) if new else got
                    if idx is not None and self._in_range(b, idx):
                        b.actors[idx].role = COLLABORATOR
                        collabs.append(idx)
                        slots[slot] = None
                        break
                    if new and idx is not None:  # placed but out of range: take it back
                        b.remove_last()
        if len(collabs) < cfg.min_collaborators:
            raise RuntimeError(f"{self.name}: could only place {len(collabs)} collaborators")
        for i in collabs:
            self._sensors(rng, cfg, b.actors[i])
        hazard = place_hazard(mode)
        present = hazard >= 0 and b.conflict_with_ego(b.actors[hazard])
        self._background(b, lanes, cfg.num_background)
        ego = b.actors[0]
        ego.has_rgb = ego.has_lidar = True
        d = [np.hypot(*(b.poses[i][0][0] - b.poses[0][0][0], b.poses[i][1][0] - b.poses[0][1][0])) for i in collabs]
        collabs = [collabs[i] for i in np.argsort(d, kind="stable")]
        return Trail(b.actors, collabs, hazard, bool(present), b.v_target, zones, mode)

    def _in_range(self, b: Builder, i: int) -> bool:
        dx = b.poses[i][0][0] - b.ego_nominal[0][0]
        dy = b.poses[i][1][0] - b.ego_nominal[1][0]
        return bool(np.hypot(dx, dy) <= b.cfg.comm_range)

    @staticmethod
    def _sensors(rng: np.random.Generator, cfg: SimConfig, a: Actor) -> None:
        """Asymmetric fleet: lack RGB w.p. p_missing_rgb, else LiDAR w.p. p_missing_lidar, never both."""
        u = rng.random()
        a.has_rgb = not (u < cfg.p_missing_rgb)
        a.has_lidar = not (cfg.p_missing_rgb <= u < cfg.p_missing_rgb + cfg.p_missing_lidar)

    @staticmethod
    def _background(b: Builder, lanes: list[Lane], n: int) -> None:
        speeds = [float(b.rng.uniform(*ln.speed)) for ln in lanes]  # one speed per lane: no ghosting
        for _ in range(n):
            for _try in range(30):
                k = int(b.rng.integers(len(lanes)))
                ln = lanes[k]
                a = sample_vehicle(b.rng, b.kind(ln.kinds), BACKGROUND, ln.path,
                                   b.rng.uniform(ln.s_lo, ln.s_hi), speeds[k])
                if b.try_add(a) is not None:
                    break

    def layout(self, b: Builder):  # pragma: no cover - abstract
        """Place ego and occluders; return (place_hazard, zones, slots, lanes).

        ``place_hazard(mode)`` places the hazard (after the collaborators) and returns
        its index or -1; ``slots``: callables returning an ``Actor`` candidate or an
        existing actor index, none of which may depend on the hazard mode;
        ``lanes``: background lanes.
        """
        raise NotImplementedError

    # helpers ------------------------------------------------------------------------
    @staticmethod
    def _slot_time(b: Builder, t_conf: float) -> float:
        """When a collaborator that drives in the hazard's lane passes the conflict point:
        anywhere in a window around the ego's arrival, drawn the same way whatever the
        trail's hazard mode, so its pose and speed say nothing about the hazard."""
        if not np.isfinite(t_conf):
            return float(b.rng.uniform(0.0, b.t[-1]))
        return float(t_conf + b.rng.uniform(*SLOT_WINDOW))

    @staticmethod
    def _time_hazard(b: Builder, make: Callable[[float], Actor], s_conf_h: float, v: float,
                     t_conf: float, mode: str) -> int:
        """Place the hazard so that it reaches its conflict point ``s_conf_h`` at the
        right time: at the ego's arrival (conflict) or well apart (harmless)."""
        if mode == "none":
            return -1
        for _ in range(60):
            if mode == "conflict":
                t_arr = t_conf + b.rng.uniform(-0.4, 0.4)
            else:
                t_arr = b.rng.uniform(-4.0, b.t[-1] + 4.0)
            a = make(s_conf_h - v * t_arr)
            if b.conflict_with_ego(a) == (mode == "conflict") and b.clear_of_others(a):
                return b.add(a)
        return -1



SCENARIOS: dict[str, type[Scenario]] = {}  # name -> class, in registration order


def register_scenario(cls: type[Scenario]) -> type[Scenario]:
    """Class decorator: add ``cls`` to ``SCENARIOS`` under its name (ids must stay unique)."""
    taken = {c.id: n for n, c in SCENARIOS.items()}
    if cls.id in taken and taken[cls.id] != cls.name:
        raise ValueError(f"scenario {cls.name!r}: id {cls.id} already belongs to {taken[cls.id]!r}")
    SCENARIOS[cls.name] = cls
    return cls


def scenario_class(name: str) -> type[Scenario]:
    """The registered scenario ``name``, or a ValueError naming the valid ones."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid names: {sorted(SCENARIOS)}")
    return SCENARIOS[name]


def check_config(name: str, cfg: SimConfig) -> SimConfig:
    """``cfg.validate()`` plus what depends on the scenario: the collaborators it asks for must
    fit the scenario's placement capacity. Returns ``cfg``."""
    cfg.validate()
    cap = scenario_class(name).capacity
    if cfg.max_collaborators > cap:
        raise ValueError(f"SimConfig.max_collaborators: ({cfg.max_collaborators}) exceeds the capacity of scenario "
                         f"{name!r}, which can place at most {cap} collaborators")
    return cfg
