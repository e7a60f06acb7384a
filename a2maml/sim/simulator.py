"""The simulator: trail state, ego dynamics, sensors, privileged expert, top-down map."""
from __future__ import annotations

import numpy as np

from .actors import (ACCEL, BRAKE_DECEL, BUILDING, CAMERA_HEIGHT, COLLABORATOR, EGO, HAZARD,
                     LIDAR_ABOVE_ROOF, OCCLUDER, BACKGROUND, nominal_s, overlaps)
from .config import SimConfig
from .geometry import PathTable, box_corners, boxes_overlap_any
from .kernels import active, resolve_backend, sensor_hits_kernel, using
from .raycast import Boxes, SensorRig
from .scenarios import EXTRA_COMMIT, Scenario, Trail, check_config, scenario_class

# a sensor "sees" the hazard when at least this many rays hit it
MIN_LIDAR_RETURNS = 3
MIN_PIXELS = 2
COLLISION_REWARD = -10.0

ROLE_COLOURS = {
    EGO: (30, 220, 60), COLLABORATOR: (40, 200, 255), HAZARD: (255, 40, 40),
    OCCLUDER: (255, 160, 0), BACKGROUND: (200, 200, 200), BUILDING: (120, 90, 70),
}


class Simulator:
    """One scenario, one trail at a time. See docs/simulator.md for the API.

    ``backend``: "numba" (compiled hot spots, the default) or "numpy" (the reference); both give
    the same trails (a2maml/sim/kernels.py). None: ``$A2MAML_SIM_BACKEND``, else numba if it imports."""

    def __init__(self, scenario: Scenario, cfg: SimConfig | None = None, backend: str | None = None) -> None:
        self.cfg = check_config(scenario.name, cfg or SimConfig())
        self.scenario = scenario
        self.backend = resolve_backend(backend)
        self.rig = SensorRig(self.cfg.camera, self.cfg.lidar, backend=self.backend)
        self.ground = scenario.ground()
        self.num_agents = self.cfg.num_agents
        self.trail: Trail | None = None

    # ------------------------------------------------------------------------------
    def reset(self, seed: int):
        """Start trail ``seed`` (deterministic: same seed and config give the same trail)."""
        with using(self.backend):
            return self._reset(seed)

    def _reset(self, seed: int):
        seed = int(seed)
        rng = np.random.default_rng(seed)
        tr = self.scenario.sample(rng, self.cfg)
        self.trail, self.seed = tr, seed
        acts = tr.actors
        self.table = PathTable([a.path for a in acts])
        self.pidx = np.arange(len(acts))
        self.s = np.array([a.s0 for a in acts], np.float64)
        self.v = np.array([a.speed for a in acts], np.float64)
        self.dims = np.array([[a.length, a.width, a.height] for a in acts], np.float64)
        self.colour = np.stack([a.colour for a in acts]).astype(np.float32)
        self.roles = np.array([a.role for a in acts])
        self.agents = np.array([0] + tr.collaborators, np.int64)
        self.has_rgb = np.array([acts[i].has_rgb for i in self.agents])
        self.has_lidar = np.array([acts[i].has_lidar for i in self.agents])
        self.movers = np.flatnonzero(self.roles[1:] != BUILDING) + 1  # what the expert predicts
        self._armed = [False] * len(tr.zones)
        # actors some connected agent's sensor has hit so far (what a fleet-grounded expert knows)
        self._seen = np.zeros(len(acts), bool)
        self.frame = 0
        self.done = False
        return self._observe()

    def step(self, brake: int):
        """Advance one frame; ``brake`` = 1 brakes, 0 accelerates toward the target speed."""
        with using(self.backend):
            return self._step(brake)

    def _step(self, brake: int):
        if self.trail is None:
            raise RuntimeError("call reset() before step()")
        if self.done:
            raise RuntimeError("the trail is over; call reset()")
        dt = self.cfg.dt
        v0 = self.v[0]
        v = max(0.0, v0 - BRAKE_DECEL * dt) if int(brake) else min(self.trail.ego_target_speed, v0 + ACCEL * dt)
        self.v[0] = v
        self.s += self.v * dt  # the ego by its dynamics, everyone else at constant speed
        self.frame += 1
        collision = self._collision()
        terminated = collision
        truncated = (not terminated) and self.frame >= self.cfg.episode_length - 1
        self.done = terminated or truncated
        reward = COLLISION_REWARD if collision else v * dt  # progress in metres
        obs, info = self._observe()
        info["collision"] = collision
        return obs, float(reward), bool(terminated), bool(truncated), info

    # ------------------------------------------------------------------------------
    def poses(self):
        return self.table.pose(self.pidx, self.s)

    def _collision(self) -> bool:
        x, y, yaw = self.poses()
        c, s = np.cos(yaw), np.sin(yaw)
        L, W = self.dims[:, 0] / 2, self.dims[:, 1] / 2
        return boxes_overlap_any(x[0], y[0], c[0], s[0], L[0], W[0], x[1:], y[1:], c[1:], s[1:], L[1:], W[1:])

    def expert_brake(self) -> int:
        """Privileged expert: brake if the ego, continuing without braking, would
        overlap (with safety margins) any other vehicle predicted at constant
        speed along its path within the horizon. When the ego is about to enter
        (or is inside) a commit zone (the oncoming lane while overtaking, the
        intersection box) the horizon is extended until it would leave the zone,
        because stopping inside such a zone is not safe. With ``expert_knows="fleet"``
        (default) it predicts only the vehicles that some connected agent's sensor
        has hit in this trail so far, so every brake is explained by what the fleet
        sensed; ``"all"`` predicts every vehicle (omniscient)."""
        with using(self.backend):
            return self._expert_brake()

    def _expert_brake(self) -> int:
        cfg, tr = self.cfg, self.trail
        dt = cfg.dt
        n_h = max(1, int(round(cfg.expert_horizon / dt)))
        n_max = n_h + int(round(EXTRA_COMMIT / dt))
        s_nom = nominal_s(self.s[0], self.v[0], tr.ego_target_speed, n_max, dt)[1:]
        n = n_h
        for k, (z0, z1) in enumerate(tr.zones):
            if self.s[0] < z1 and s_nom[n_h - 1] >= z0:
                self._armed[k] = True  # stays armed: no creeping in and out of the horizon
            if self._armed[k] and self.s[0] < z1:
                n = max(n, min(int(np.searchsorted(s_nom, z1)) + 1, n_max))
        t = dt * np.arange(1, n + 1)
        m = self.movers
        if cfg.expert_knows == "fleet":
            m = m[self._seen[m]]
        if len(m) == 0:
            return 0
        pe = self.table.pose(np.zeros(n, np.int64), s_nom[:n])
        so = self.s[m, None] + self.v[m, None] * t[None, :]
        po = self.table.pose(np.broadcast_to(m[:, None], so.shape), so)
        de = (self.dims[0, 0], self.dims[0, 1])
        do = (self.dims[m, 0, None], self.dims[m, 1, None])
        return int(overlaps(pe, de, po, do, speed_b=self.v[m, None]))

    def zone_distance(self) -> float:
        """Metres of the ego's path past the start of the first commit zone it has not left
        (negative before it; the last zone's once all are left): where the ego is relative
        to its decision point, the cell key of kinematic balancing (a2maml/data/balance.py)."""
        zones = self.trail.zones
        if not zones:
            return float("nan")
        z0 = next((a for a, b in zones if self.s[0] < b), zones[-1][0])
        return float(self.s[0] - z0)

    # ------------------------------------------------------------------------------
    def _observe(self):
        cfg = self.cfg
        A, P = self.num_agents, cfg.lidar.num_points
        H, Wd = cfg.camera.height, cfg.camera.width
        x, y, yaw = self.poses()
        ag = self.agents
        # cull boxes that no sensor can reach
        far = float(self.rig.far)
        rad = 0.5 * np.hypot(self.dims[:, 0], self.dims[:, 1])
        dist = np.hypot(x[None, :] - x[ag, None], y[None, :] - y[ag, None])
        keep = np.flatnonzero((dist - rad[None, :] < far).any(0))
        lookup = np.full(len(x), -1, np.int64)
        lookup[keep] = np.arange(len(keep))
        f32 = np.float32
        boxes = Boxes(x[keep].astype(f32), y[keep].astype(f32), yaw[keep].astype(f32),
                      self.dims[keep, 0].astype(f32), self.dims[keep, 1].astype(f32),
                      self.dims[keep, 2].astype(f32), self.colour[keep])
        cam_h = np.full(len(ag), CAMERA_HEIGHT, f32)
        lid_h = (self.dims[ag, 2] + LIDAR_ABOVE_ROOF).astype(f32)
        r = self.rig.cast(boxes, x[ag], y[ag], yaw[ag], cam_h, lid_h, lookup[ag],
                          self.has_rgb, self.has_lidar, self.ground)
        n = len(ag)
        rgb = np.zeros((A, 3, H, Wd), np.uint8)
        pts = np.zeros((A, P, 3), np.float32)
        mask = np.zeros((A, P), np.int8)
        rgb[:n], pts[:n], mask[:n] = r["rgb"], r["points"], r["mask"]
        rgb_av = np.zeros(A, np.int8)
        lid_av = np.zeros(A, np.int8)
        rgb_av[:n], lid_av[:n] = self.has_rgb, self.has_lidar
        valid = np.zeros(A, np.int8)
        valid[:n] = 1
        # poses in the ego frame
        dx, dy = x[ag] - x[0], y[ag] - y[0]
        c, s = np.cos(yaw[0]), np.sin(yaw[0])
        pose = np.zeros((A, 3), np.float32)
        pose[:n, 0] = c * dx + s * dy
        pose[:n, 1] = -s * dx + c * dy
        pose[:n, 2] = (yaw[ag] - yaw[0] + np.pi) % (2 * np.pi) - np.pi
        pose[0] = 0.0
        in_range = np.zeros(A, np.int8)
        in_range[:n] = np.hypot(dx, dy) <= cfg.comm_range
        speed = np.zeros(A, np.float32)
        speed[:n] = self.v[ag]
        hits = self._sensor_hits(r, n, len(keep))  # [n, 2, boxes]
        self._seen[keep[hits[in_range[:n].astype(bool)].any(axis=(0, 1))]] = True
        vis = np.zeros((A, 2), np.int8)
        hazard_hit = np.zeros((A, P), np.int8)  # which LiDAR returns hit the hazard (the map loss's target)
        hz = self.trail.hazard
        if hz >= 0 and lookup[hz] >= 0:
            vis[:n] = hits[:, :, lookup[hz]]
            hazard_hit[:n] = r["lidar_id"] == lookup[hz]
        obs = {"agents": {
            "rgb": {"pixels": rgb, "available": rgb_av},
            "lidar": {"points": pts, "mask": mask, "available": lid_av},
            "valid": valid, "in_range": in_range, "pose": pose, "speed": speed}}
        info = {"expert_brake": self.expert_brake(), "hazard_present": bool(self.trail.hazard_present),
                "hazard_visible": vis, "lidar_hazard_hit": hazard_hit, "trail_seed": self.seed, "frame": self.frame,
                "zone_distance": self.zone_distance()}
        return obs, info

    @staticmethod
    def _sensor_hits(r, n: int, n_boxes: int) -> np.ndarray:
        """[n, 2, boxes] bool: agent k's camera hits the box with >= MIN_PIXELS pixels
        (modality 0) or its LiDAR with >= MIN_LIDAR_RETURNS returns (modality 1).
        An agent without the sensor has only SKY_ID hits, so it sees nothing."""
        hits = np.zeros((n, 2, n_boxes), bool)
        if n_boxes and active() == "numba":
            sensor_hits_kernel(r["cam_id"].reshape(n, -1), r["lidar_id"].reshape(n, -1), MIN_PIXELS,
                               MIN_LIDAR_RETURNS, hits)
            return hits
        for k, (ids, least) in enumerate(((r["cam_id"], MIN_PIXELS), (r["lidar_id"], MIN_LIDAR_RETURNS))):
            flat = ids.reshape(n, -1)
            ok = flat >= 0  # SKY_ID and GROUND_ID are negative
            agent = np.broadcast_to(np.arange(n)[:, None], flat.shape)[ok]
            counts = np.bincount(agent * n_boxes + flat[ok], minlength=n * n_boxes)
            hits[:, k] = counts.reshape(n, n_boxes) >= least
        return hits

    # ------------------------------------------------------------------------------
    def render_topdown(self, size_px: int = 384, extent: float = 110.0) -> np.ndarray:
        """Top-down map (north up) centred ahead of the ego: roads, actors by role,
        camera fields of view and LiDAR ranges of the connected vehicles."""
        from PIL import Image, ImageDraw

        if self.trail is None:
            raise RuntimeError("call reset() first")
        x, y, yaw = self.poses()
        cx = x[0] + 0.3 * extent * np.cos(yaw[0])
        cy = y[0] + 0.3 * extent * np.sin(yaw[0])
        res = extent / size_px
        u = cx - extent / 2 + (np.arange(size_px) + 0.5) * res
        v = cy + extent / 2 - (np.arange(size_px) + 0.5) * res
        gx, gy = np.meshgrid(u, v)
        img = self.ground.lookup(gx.ravel(), gy.ravel()).reshape(size_px, size_px, 3).astype(np.uint8)
        im = Image.fromarray(img)
        dr = ImageDraw.Draw(im, "RGBA")

        def px(wx, wy):
            return ((wx - (cx - extent / 2)) / res, ((cy + extent / 2) - wy) / res)

        fov = np.deg2rad(self.cfg.camera.fov_deg)
        for k, i in enumerate(self.agents):
            col = ROLE_COLOURS[EGO if k == 0 else COLLABORATOR]
            if self.has_lidar[k]:
                rr = self.cfg.lidar.max_range / res
                p0 = px(x[i], y[i])
                dr.ellipse([p0[0] - rr, p0[1] - rr, p0[0] + rr, p0[1] + rr], outline=col + (140,))
            if self.has_rgb[k]:
                L = 35.0
                a = np.linspace(yaw[i] - fov / 2, yaw[i] + fov / 2, 12)
                poly = [px(x[i], y[i])] + [px(x[i] + L * np.cos(t), y[i] + L * np.sin(t)) for t in a]
                dr.polygon(poly, fill=col + (50,), outline=col + (160,))
        roles = self.roles.copy()
        corners = box_corners(x, y, yaw, self.dims[:, 0], self.dims[:, 1])
        order = np.argsort(roles == BUILDING)[::-1]  # buildings first, vehicles on top
        for i in order:
            role = EGO if i == 0 else roles[i]
            if i == self.trail.hazard:
                role = HAZARD
            poly = [px(cx_, cy_) for cx_, cy_ in corners[i]]
            dr.polygon(poly, fill=ROLE_COLOURS[role] + (255,), outline=(0, 0, 0, 255))
        return np.asarray(im, dtype=np.uint8)


def make_sim(name: str, cfg: SimConfig | dict | None = None, backend: str | None = None) -> Simulator:
    """Simulator for scenario ``name`` (one of ``SCENARIOS``); ``backend`` as in ``Simulator``."""
    scenario = scenario_class(name)
    if cfg is None or isinstance(cfg, dict):
        cfg = SimConfig.from_dict(cfg)
    return Simulator(scenario(), cfg, backend=backend)
