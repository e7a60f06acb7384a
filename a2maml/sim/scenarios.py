"""The three AutoCastSim-style scenarios: overtaking, left turn, red-light violation.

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

from .actors import (BACKGROUND, COLLABORATOR, EGO, HAZARD, OCCLUDER, Actor, building, nominal_s,
                     overlap_any, sample_vehicle)
from .config import SimConfig
from .geometry import Path
from .raycast import GroundMap

LANE = 3.5  # lane width (m)
EXTRA_COMMIT = 6.0  # max seconds the expert extends its horizon to clear a commit zone
# a collaborator in the hazard's lane passes the conflict point this many seconds
# after the ego would (negative: before); retried while it conflicts with the ego
SLOT_WINDOW = (-6.0, 8.0)
HAZARD_MODES = ("conflict", "harmless", "none")
# metres between the ego's start and where its commit zone begins, per scenario
# (SimConfig.start_extra moves both ends back: 13 m puts every braking trail's onset
# inside the trail, at the price of a stronger position prior; docs/simulator.md)
START = {"overtaking": (15.0, 45.0), "left_turn": (15.0, 40.0), "red_light": (15.0, 40.0)}

GRASS = np.array([85, 115, 65], np.uint8)
ROAD = np.array([62, 62, 68], np.uint8)
WHITE = np.array([235, 235, 235], np.uint8)
YELLOW = np.array([230, 190, 50], np.uint8)
SIDEWALK = np.array([150, 148, 142], np.uint8)
GRAVEL = np.array([118, 108, 92], np.uint8)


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


class Painter:
    """Paints axis-aligned road features into a ground texture in world metres."""

    def __init__(self, bounds, res, base):
        self.x0, self.x1, self.y0, self.y1 = bounds
        self.res = res
        nx = int(round((self.x1 - self.x0) / res))
        ny = int(round((self.y1 - self.y0) / res))
        self.img = np.empty((ny, nx, 3), np.uint8)
        self.img[:] = base
        self.base = base

    def rect(self, x0, x1, y0, y1, colour):
        i0 = int(np.clip(np.floor((x0 - self.x0) / self.res), 0, self.img.shape[1]))
        i1 = int(np.clip(np.ceil((x1 - self.x0) / self.res), 0, self.img.shape[1]))
        j0 = int(np.clip(np.floor((y0 - self.y0) / self.res), 0, self.img.shape[0]))
        j1 = int(np.clip(np.ceil((y1 - self.y0) / self.res), 0, self.img.shape[0]))
        self.img[j0:j1, i0:i1] = colour

    def hline(self, y, x0, x1, colour, w=0.2, dash=None):
        self._line(x0, x1, lambda a, b: self.rect(a, b, y - w / 2, y + w / 2, colour), dash)

    def vline(self, x, y0, y1, colour, w=0.2, dash=None):
        self._line(y0, y1, lambda a, b: self.rect(x - w / 2, x + w / 2, a, b, colour), dash)

    @staticmethod
    def _line(a0, a1, draw, dash):
        if dash is None:
            draw(a0, a1)
            return
        on, off = dash
        a = a0
        while a < a1:
            draw(a, min(a + on, a1))
            a += on + off

    def ground(self) -> GroundMap:
        return GroundMap(self.img, self.x0, self.y0, self.res, self.base.astype(np.float32))


class Builder:
    """Places actors of one trail, rejecting any that would overlap others or
    put the (never braking) ego on a collision course by accident."""

    def __init__(self, rng: np.random.Generator, cfg: SimConfig):
        self.rng, self.cfg = rng, cfg
        n = cfg.episode_length + int(round((cfg.expert_horizon + EXTRA_COMMIT) / cfg.dt))
        self.t = np.arange(n + 1) * cfg.dt
        self.actors: list[Actor] = []
        self.poses: list[tuple] = []

    def set_ego(self, ego: Actor, v_target: float) -> None:
        self.actors.insert(0, ego)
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
        return bool(overlap_any(self.ego_nominal, dims_e, p, dims_a, speed_b=a.speed).any()
                    or overlap_any(self.ego_stopped, dims_e, p, dims_a).any())

    def clear_of_others(self, a: Actor) -> bool:
        """No overlap (1 m gap lengthwise) with any placed non-ego actor during the window."""
        p = a.traj(self.t)
        for b, pb in zip(self.actors[1:], self.poses[1:]):
            if overlap_any(p, (a.length, a.width), pb, (b.length, b.width), lon=0.75, lat=0.1).any():
                return False
        return True

    def add(self, a: Actor) -> int:
        self.actors.append(a)
        self.poses.append(a.traj(self.t))
        return len(self.actors) - 1

    def try_add(self, a: Actor) -> int | None:
        """Add ``a`` unless it would conflict with the never-braking ego or overlap another actor."""
        if not self.conflict_with_ego(a) and self.clear_of_others(a):
            return self.add(a)
        return None

    def remove_last(self) -> None:
        self.actors.pop()
        self.poses.pop()

    def kind(self, kinds, p=None) -> str:
        return str(kinds[self.rng.choice(len(kinds), p=p)])


class Scenario:
    """Base class: subclasses define roads (``paint``), lanes and ``layout``."""

    name = ""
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

        Order matters for the benchmark (issue 11): the collaborators are placed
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
        for _ in range(3):  # passes over the slots, in case some fail
            for slot in rng.permutation(len(slots)):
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
        trail's hazard mode, so its pose and speed say nothing about the hazard (issue 11)."""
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


# ====================================================================================
class Overtaking(Scenario):
    """Narrow two-way road along x; a truck blocks the ego's lane and hides
    oncoming traffic; the ego's path pulls into the oncoming lane to pass."""

    name = "overtaking"
    capacity = 4
    bounds = (-150.0, 330.0, -40.0, 40.0)
    offroad = GRASS

    def __init__(self):
        self.east = Path.line((-300.0, -LANE / 2), (600.0, -LANE / 2))  # s = x + 300
        self.west = Path.line((600.0, LANE / 2), (-300.0, LANE / 2))  # s = 600 - x
        self.park_s = Path.line((-300.0, -5.0), (600.0, -5.0))
        self.park_n = Path.line((600.0, 5.0), (-300.0, 5.0))

    def paint(self, p: Painter) -> None:
        p.rect(p.x0, p.x1, -6.5, 6.5, GRAVEL)
        p.rect(p.x0, p.x1, -LANE, LANE, ROAD)
        p.hline(0.0, p.x0, p.x1, YELLOW, 0.25, dash=(3.0, 5.0))  # dashed centre line: passing allowed
        p.hline(-LANE + 0.15, p.x0, p.x1, WHITE, 0.25)
        p.hline(LANE - 0.15, p.x0, p.x1, WHITE, 0.25)

    def layout(self, b: Builder):
        rng = b.rng
        truck = sample_vehicle(rng, "truck", OCCLUDER, self.east, 0.0, 0.0)
        x_t = rng.uniform(20.0, 26.0)
        v_t = 0.0 if rng.random() < 0.5 else rng.uniform(1.0, 3.0)
        truck.s0, truck.speed = x_t + 300.0, v_t
        rear, front = x_t - truck.length / 2, x_t + truck.length / 2
        # ego path: pull out 14 m behind the truck, return once clear of it
        x_p0 = rear - 14.0
        x_p1 = x_p0 + 10.0
        x_r0 = front + 6.0 + v_t * b.t[-1]
        x_r1 = x_r0 + 12.0
        pts = np.concatenate([
            [[-300.0, -LANE / 2]],
            Path.lane_change_points(x_p0, x_p1, -LANE / 2, LANE / 2),
            Path.lane_change_points(x_r0, x_r1, LANE / 2, -LANE / 2),
            [[600.0, -LANE / 2]]])
        path = Path(pts)
        v_target = rng.uniform(8.5, 10.5)
        s_p0 = path.project((x_p0, -LANE / 2))
        s_start = s_p0 - (rng.uniform(*START["overtaking"]) + b.cfg.start_extra)
        ego = sample_vehicle(rng, "sedan", EGO, path, s_start, rng.uniform(6.0, v_target))
        b.v_target = v_target
        b.set_ego(ego, v_target)
        b.add(truck)
        zones = [(s_p0, path.project((x_r1, -LANE / 2)) + ego.length / 2)]
        # hazard: oncoming vehicle; on conflict it meets the ego just after the pull-out
        v_h = rng.uniform(8.0, 13.0)
        kind_h = b.kind(("sedan", "suv", "van"))
        x_m = rng.uniform(x_p1 - 2.0, x_p1 + 8.0)
        t_m = b.ego_time_at(path.project((x_m, LANE / 2)))
        hz = sample_vehicle(rng, kind_h, HAZARD, self.west, 0.0, v_h)

        def make(s0):
            hz.s0 = s0
            return hz

        def place_hazard(mode):
            return self._time_hazard(b, make, 600.0 - x_m, v_h, t_m, mode)
        x_e0 = b.ego_nominal[0][0]

        def ahead(lo, hi):
            return lambda: sample_vehicle(rng, b.kind(("sedan", "suv", "van")), COLLABORATOR, self.east,
                                          front + rng.uniform(lo, hi) + 300.0, rng.uniform(10.5, 12.5))

        def oncoming():
            # a car in the oncoming lane at the hazard's speed (a platoon: they never catch up),
            # timed by _slot_time, not by the hazard: the same in trails without one
            t_f = self._slot_time(b, t_m)
            return sample_vehicle(rng, b.kind(("sedan", "suv", "van")), COLLABORATOR, self.west,
                                  600.0 - x_m - v_h * t_f, v_h)

        def parked():
            return sample_vehicle(rng, b.kind(("sedan", "suv", "van")), COLLABORATOR, self.park_n,
                                  600.0 - (x_t + rng.uniform(0.0, 40.0)), 0.0)

        slots = [ahead(8.0, 25.0), ahead(30.0, 55.0), oncoming, parked]
        lanes = [
            Lane(self.east, front + 60.0 + 300.0, 280.0 + 300.0, (10.5, 12.5)),
            Lane(self.west, 600.0 - 300.0, 600.0 - (x_t + 60.0), (8.0, 13.0)),
            Lane(self.west, 600.0 - (x_e0 - 8.0), 600.0 + 140.0, (8.0, 13.0)),
            Lane(self.park_s, -140.0 + 300.0, 280.0 + 300.0, (0.0, 0.0), ("sedan", "suv", "van")),
            Lane(self.park_n, 600.0 - 280.0, 600.0 + 140.0, (0.0, 0.0), ("sedan", "suv", "van")),
        ]
        return place_hazard, zones, slots, lanes


# ====================================================================================
class _Intersection(Scenario):
    """A four-way intersection of two 4-lane roads (per direction: a left-turn
    lane next to the centre line and a through lane), with corner buildings."""

    capacity = 4
    R = 300.0  # half length of the lane paths

    def __init__(self):
        R, h = self.R, LANE / 2
        self.nb_l = Path.line((h, -R), (h, R))
        self.nb_t = Path.line((3 * h, -R), (3 * h, R))
        self.sb_l = Path.line((-h, R), (-h, -R))
        self.sb_t = Path.line((-3 * h, R), (-3 * h, -R))
        self.eb_i = Path.line((-R, -h), (R, -h))
        self.eb_o = Path.line((-R, -3 * h), (R, -3 * h))
        self.wb_i = Path.line((R, h), (-R, h))
        self.wb_o = Path.line((R, 3 * h), (-R, 3 * h))

    def paint(self, p: Painter) -> None:
        W = 2 * LANE
        p.rect(-W, W, p.y0, p.y1, ROAD)
        p.rect(p.x0, p.x1, -W, W, ROAD)
        for sgn in (-1, 1):
            for a0, a1 in ((p.y0, -W - 0.5), (W + 0.5, p.y1)):
                p.vline(sgn * 0.15, a0, a1, YELLOW, 0.2)  # double yellow centre line
                p.vline(sgn * LANE, a0, a1, WHITE, 0.2, dash=(3.0, 6.0))
                p.vline(sgn * (W - 0.2), a0, a1, WHITE, 0.2)
            for a0, a1 in ((p.x0, -W - 0.5), (W + 0.5, p.x1)):
                p.hline(sgn * 0.15, a0, a1, YELLOW, 0.2)
                p.hline(sgn * LANE, a0, a1, WHITE, 0.2, dash=(3.0, 6.0))
                p.hline(sgn * (W - 0.2), a0, a1, WHITE, 0.2)
        p.rect(0.0, W, -W - 0.9, -W - 0.4, WHITE)  # stop lines
        p.rect(-W, 0.0, W + 0.4, W + 0.9, WHITE)
        p.rect(-W - 0.9, -W - 0.4, -W, 0.0, WHITE)
        p.rect(W + 0.4, W + 0.9, 0.0, W, WHITE)

    def _buildings(self, b: Builder) -> None:
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = b.rng.uniform(11.0, 14.0)
                x0, x1 = sorted((sx * c, sx * 70.0))
                y0, y1 = sorted((sy * c, sy * 70.0))
                b.add(building(b.rng, x0, x1, y0, y1, b.rng.uniform(8.0, 25.0)))

    def _waiting(self, b: Builder, path: Path, stop_s: float, kinds=("sedan", "suv", "van"), extra=(0.0, 1.0)):
        """Candidate for a vehicle stopped with its front at arc length ``stop_s``."""
        rng = b.rng

        def make():
            a = sample_vehicle(rng, b.kind(kinds), COLLABORATOR, path, 0.0, 0.0)
            a.s0 = stop_s - a.length / 2 - rng.uniform(*extra)
            return a
        return make

    def _lanes_common(self):
        R = self.R
        return [
            Lane(self.eb_i, R - 120.0, R - 10.0, (0.0, 0.0)),  # waiting at the red (west side)
            Lane(self.wb_i, R - 120.0, R - 10.0, (0.0, 0.0)),  # waiting at the red (east side)
            Lane(self.eb_o, R + 10.0, R + 120.0, (8.0, 12.0)),  # leaving to the east
            Lane(self.wb_o, R + 10.0, R + 120.0, (8.0, 12.0)),  # leaving to the west
            Lane(self.sb_t, R + 10.0, R + 120.0, (8.0, 12.0)),  # leaving to the south
        ]


class LeftTurn(_Intersection):
    """The ego turns left at a yield sign; a truck waiting in the opposite
    left-turn lane hides oncoming straight traffic."""

    name = "left_turn"

    def layout(self, b: Builder):
        rng, R, h = b.rng, self.R, LANE / 2
        W = 2 * LANE
        centre, rad = (-W, -W), W + h  # arc from (h, -W) heading north to (-W, h) heading west
        pts = np.concatenate([[[h, -R]], Path.arc_points(centre, rad, 0.0, np.pi / 2), [[-R, h]]])
        path = Path(pts)
        v_target = rng.uniform(7.5, 9.5)
        s_stop = R - W  # ego centre at the stop line y = -W
        ego = sample_vehicle(rng, "sedan", EGO, path, 0.0, 0.0)
        z0 = s_stop - ego.length / 2 - 1.0
        ego.s0 = z0 - (rng.uniform(*START["left_turn"]) + b.cfg.start_extra)
        ego.speed = rng.uniform(5.0, v_target)
        b.v_target = v_target
        b.set_ego(ego, v_target)
        s_arc_end = s_stop + rad * np.pi / 2
        zones = [(z0, s_arc_end + ego.length / 2 + 1.0)]
        self._buildings(b)
        # occluder: truck (sometimes a van) waiting to turn left in the opposite left-turn lane
        truck = sample_vehicle(rng, "truck" if rng.random() < 0.8 else "van", OCCLUDER, self.sb_l, 0.0, 0.0)
        truck.s0 = (R - W - 0.5) - truck.length / 2 - rng.uniform(0.0, 1.0)
        b.add(truck)
        # hazard: oncoming straight vehicle in the southbound through lane
        th = np.arccos((-3 * h - centre[0]) / rad)  # where the arc crosses x = -3h
        y_c = centre[1] + rad * np.sin(th)
        s_conf_e = s_stop + rad * th
        v_h = rng.uniform(9.0, 14.0)
        hz = sample_vehicle(rng, b.kind(("sedan", "suv", "van")), HAZARD, self.sb_t, 0.0, v_h)

        def make(s0):
            hz.s0 = s0
            return hz
        t_conf = b.ego_time_at(s_conf_e)

        def place_hazard(mode):
            return self._time_hazard(b, make, R - y_c, v_h, t_conf, mode)

        def follower():
            # a car in the oncoming through lane at the hazard's speed, timed by _slot_time
            t_f = self._slot_time(b, t_conf)
            return sample_vehicle(rng, b.kind(("sedan", "suv", "van")), COLLABORATOR, self.sb_t,
                                  R - y_c - v_h * t_f, v_h)

        def behind_truck():
            a = sample_vehicle(rng, b.kind(("sedan", "suv", "van")), COLLABORATOR, self.sb_l, 0.0, 0.0)
            a.s0 = truck.s0 - truck.length / 2 - rng.uniform(1.5, 3.0) - a.length / 2
            return a

        slots = [follower, behind_truck,
                 self._waiting(b, self.wb_i, R - W - 0.5), self._waiting(b, self.eb_i, R - W - 0.5)]
        lanes = self._lanes_common() + [
            Lane(self.nb_t, R - 120.0, R + 120.0, (8.0, 12.0)),  # parallel lane, never crossed
            Lane(self.sb_l, R - 60.0, R - 20.0, (0.0, 0.0)),  # queue behind the truck
            Lane(self.sb_t, R - 120.0, R - 40.0, (9.0, 14.0)),  # oncoming, only if harmless
        ]
        return place_hazard, zones, slots, lanes


class RedLight(_Intersection):
    """The ego crosses straight on green while a vehicle runs the red light
    on the cross street; left-turn queues and corner buildings hide it."""

    name = "red_light"

    def layout(self, b: Builder):
        rng, R, h = b.rng, self.R, LANE / 2
        W = 2 * LANE
        path = self.nb_t
        v_target = rng.uniform(8.5, 10.5)
        ego = sample_vehicle(rng, "sedan", EGO, path, 0.0, 0.0)
        z0 = R - W - ego.length / 2 - 1.0
        ego.s0 = z0 - (rng.uniform(*START["red_light"]) + b.cfg.start_extra)
        ego.speed = rng.uniform(6.0, v_target)
        b.v_target = v_target
        b.set_ego(ego, v_target)
        zones = [(z0, R + W + ego.length / 2 + 1.0)]
        self._buildings(b)
        # occluders: tall vehicles queued in the ego's left-turn lane, on the ego's left
        q1 = sample_vehicle(rng, b.kind(("truck", "van", "suv"), p=(0.4, 0.4, 0.2)), OCCLUDER, self.nb_l, 0.0, 0.0)
        q1.s0 = R - W - 0.5 - q1.length / 2 - rng.uniform(0.0, 1.0)
        i_q1 = b.add(q1)
        q2 = sample_vehicle(rng, b.kind(("van", "truck", "suv", "sedan")), OCCLUDER, self.nb_l, 0.0, 0.0)
        q2.s0 = q1.s0 - q1.length / 2 - rng.uniform(1.5, 3.0) - q2.length / 2
        b.add(q2)
        # hazard: red-light violator from the west in the eastbound outer lane
        v_h = rng.uniform(10.0, 15.0)
        hz = sample_vehicle(rng, b.kind(("sedan", "suv", "van")), HAZARD, self.eb_o, 0.0, v_h)

        def make(s0):
            hz.s0 = s0
            return hz
        t_conf = b.ego_time_at(R - 3 * h)

        def place_hazard(mode):
            return self._time_hazard(b, make, R + 3 * h, v_h, t_conf, mode)

        slots = [lambda: i_q1,  # the first queued vehicle itself is connected
                 self._waiting(b, self.wb_i, R - W - 0.5),
                 self._waiting(b, self.eb_i, R - W - 0.5, extra=(0.0, 6.0)),
                 self._waiting(b, self.sb_l, R - W - 0.5)]
        lanes = self._lanes_common() + [
            Lane(self.nb_t, ego.s0 + 30.0, R + 120.0, (max(11.0, v_target + 1.0), 13.0)),  # ahead, faster
            Lane(self.nb_l, R - 80.0, q2.s0 - 8.0, (0.0, 0.0)),  # rest of the left-turn queue
            Lane(self.sb_t, R - 120.0, R + 120.0, (8.0, 12.0)),
            Lane(self.sb_l, R - 60.0, R - 15.0, (0.0, 0.0)),
        ]
        return place_hazard, zones, slots, lanes


SCENARIOS: dict[str, type[Scenario]] = {
    "overtaking": Overtaking,
    "left_turn": LeftTurn,
    "red_light": RedLight,
}
