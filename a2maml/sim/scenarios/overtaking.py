"""Overtaking: a truck parked in the ego's lane hides oncoming traffic on a narrow two-way road
(layout numbers in docs/simulator.md)."""
from __future__ import annotations

import numpy as np

from ..actors import COLLABORATOR, EGO, HAZARD, OCCLUDER, sample_vehicle
from ..geometry import Path
from ..ground import GRASS, GRAVEL, ROAD, WHITE, YELLOW, Painter
from .base import LANE, Builder, Lane, Scenario, register_scenario


@register_scenario
class Overtaking(Scenario):
    """Narrow two-way road along x; a truck blocks the ego's lane and hides
    oncoming traffic; the ego's path pulls into the oncoming lane to pass."""

    name = "overtaking"
    id = 0
    title = "Overtaking"
    env_id = "a2maml/Overtaking-v0"
    start = (15.0, 45.0)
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
        s_start = s_p0 - (rng.uniform(*self.start) + b.cfg.start_extra)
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

