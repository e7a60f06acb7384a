"""The two intersection scenarios, left turn and red-light violation, on one four-way
intersection of two 4-lane roads with corner buildings (layout numbers in docs/simulator.md)."""
from __future__ import annotations

import numpy as np

from ..actors import COLLABORATOR, EGO, HAZARD, OCCLUDER, building, sample_vehicle
from ..geometry import Path
from ..ground import ROAD, WHITE, YELLOW, Painter
from .base import LANE, Builder, Lane, Scenario, register_scenario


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


@register_scenario
class LeftTurn(_Intersection):
    """The ego turns left at a yield sign; a truck waiting in the opposite
    left-turn lane hides oncoming straight traffic."""

    name = "left_turn"
    id = 1
    title = "Left Turn"
    env_id = "a2maml/LeftTurn-v0"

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
        ego.s0 = z0 - (rng.uniform(*self.start) + b.cfg.start_extra)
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

        def leaving_north():
            # SimConfig.lookout: a car that has crossed the box northbound, slow, 35-80 m up the
            # road: its sensors see the hazard's approach, which the truck and the corner buildings
            # hide from everyone else (nobody sees the hazard in half of the brake frames, the
            # expert reacting 40-90 m ahead); placed the same way whatever the hazard mode
            return sample_vehicle(rng, b.kind(("sedan", "suv", "van")), COLLABORATOR, self.nb_l,
                                  R + rng.uniform(35.0, 80.0), rng.uniform(1.0, 4.0))

        slots = [follower, behind_truck,
                 self._waiting(b, self.wb_i, R - W - 0.5), self._waiting(b, self.eb_i, R - W - 0.5)]
        if b.cfg.lookout:
            leaving_north.always = b.cfg.lookout_always
            slots.append(leaving_north)
        lanes = self._lanes_common() + [
            Lane(self.nb_t, R - 120.0, R + 120.0, (8.0, 12.0)),  # parallel lane, never crossed
            Lane(self.sb_l, R - 60.0, R - 20.0, (0.0, 0.0)),  # queue behind the truck
            Lane(self.sb_t, R - 120.0, R - 40.0, (9.0, 14.0)),  # oncoming, only if harmless
        ]
        return place_hazard, zones, slots, lanes


@register_scenario
class RedLight(_Intersection):
    """The ego crosses straight on green while a vehicle runs the red light
    on the cross street; left-turn queues and corner buildings hide it."""

    name = "red_light"
    id = 2
    title = "Red Light Violation"
    env_id = "a2maml/RedLightViolation-v0"

    def layout(self, b: Builder):
        rng, R, h = b.rng, self.R, LANE / 2
        W = 2 * LANE
        path = self.nb_t
        v_target = rng.uniform(8.5, 10.5)
        ego = sample_vehicle(rng, "sedan", EGO, path, 0.0, 0.0)
        z0 = R - W - ego.length / 2 - 1.0
        ego.s0 = z0 - (rng.uniform(*self.start) + b.cfg.start_extra)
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

