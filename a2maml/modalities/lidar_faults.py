"""The LiDAR's fault families (a2maml/modalities/faults.py) for this project's scan: a fixed-size set
of returns (points [n, P, 3] in the sensor's frame, x forward, y left, z up, metres; a mask [n, P]
of real returns), one ray per slot.

In the spirit of Robo3D (Kong et al., "Robo3D: Towards Robust and Reliable 3D Perception against
Corruptions", ICCV 2023: fog, wet ground, snow, motion blur, beam missing, crosstalk, incomplete
echo, cross-sensor) with the physics of the papers it builds on: LiDAR fog (Hahner et al., "Fog
Simulation on Real LiDAR Point Clouds", ICCV 2021: two-way attenuation exp(-2 alpha R) and
back-scatter returns near the sensor), LiDAR snowfall (Hahner et al., CVPR 2022: flakes intercept
beams at short range) and the motion distortion of a spinning sensor that is not compensated (a
return at azimuth theta is measured a fraction of the sweep later). Every family returns
``(points, mask)`` with zeros where the mask is False; only ``ground_z`` (metres below the sensor
where ground starts, the encoders' default) is assumed of the scan.
"""
from __future__ import annotations

import math

import torch

from .faults import by_severity, register_fault

GROUND_Z = -1.3  # metres in the sensor frame: below = a ground return (encoder.lidar.ground_z's default)
_ROBO3D = "Robo3D (ICCV 2023)"


def _gauss(u: torch.Tensor) -> torch.Tensor:
    """Standard normal numbers from uniforms (inverse CDF, tails clamped at ~5 sigma)."""
    return torch.special.ndtri(u.double().clamp(1e-7, 1 - 1e-7)).float()


def _out(points, mask):
    return points.masked_fill(~mask[..., None], 0.0), mask


def _range(points):
    return points.norm(dim=-1)


def _along_ray(points, new_range):
    """The returns moved along their own rays to ``new_range``."""
    r = _range(points).clamp_min(1e-6)
    return points * (new_range / r)[..., None]


@register_fault("lidar", "weather", "LiDAR fog (Hahner et al., ICCV 2021): a return survives the two-way attenuation "
                "exp(-2 alpha R), alpha = 0.005 .. 0.06 / m; half of the lost ones come back as back-scatter within "
                "the first metres of the ray")
def fog_scatter(scan, severity, draws):
    points, mask = scan
    alpha = by_severity((0.005, 0.01, 0.02, 0.03, 0.06), severity)
    r = _range(points)
    survives = draws.elements(0, mask.shape[-1]) < torch.exp(-2 * alpha * r)
    lost = mask & ~survives
    scatter = lost & (draws.elements(1, mask.shape[-1]) < 0.5)
    near = 1.0 + draws.elements(2, mask.shape[-1]) * (r.clamp_max(1.5 / alpha) - 1.0).clamp_min(0)
    near = torch.minimum(near, r)
    points = torch.where(scatter[..., None], _along_ray(points, near), points)
    return _out(points, (mask & survives) | scatter)


@register_fault("lidar", "weather", "LiDAR snowfall (Hahner et al., CVPR 2022; Robo3D snow): each beam intercepted by "
                "a flake with probability 0.03 .. 0.3, its return then 1-15 m from the sensor; wet returns jittered")
def snow_scatter(scan, severity, draws):
    points, mask = scan
    hit = by_severity((0.03, 0.06, 0.12, 0.2, 0.3), severity)
    n = mask.shape[-1]
    r = _range(points)
    flake = mask & (draws.elements(3, n) < hit)
    near = torch.minimum(1.0 + 14.0 * draws.elements(4, n), r)
    jitter = 0.02 * severity * _gauss(draws.elements(5, n))
    moved = torch.where(flake, near, (r + jitter).clamp_min(0.1))
    return _out(_along_ray(points, moved), mask)


@register_fault("lidar", "loss", f"{_ROBO3D} beam missing: whole laser rings (2-degree elevation bins) lost, each with "
                "probability 0.1, 0.2, 0.3, 0.45, 0.6")
def beam_missing(scan, severity, draws):
    points, mask = scan
    p = by_severity((0.1, 0.2, 0.3, 0.45, 0.6), severity)
    elevation = torch.rad2deg(torch.atan2(points[..., 2], points[..., :2].norm(dim=-1)))
    bins = 45  # 2-degree rings over [-60, 30] degrees
    ring = ((elevation + 60.0) / 2.0).long().clamp(0, bins - 1)
    lost = draws.elements(6, bins) < p  # [n, bins]
    return _out(points, mask & ~lost.gather(1, ring))


@register_fault("lidar", "spurious", f"{_ROBO3D} crosstalk: another LiDAR's pulses answer 2 .. 12 % of the rays with a "
                "spurious return at a random range (1-60 m) and elevation (-25 to 5 degrees)")
def crosstalk(scan, severity, draws):
    points, mask = scan
    share = by_severity((0.02, 0.04, 0.06, 0.09, 0.12), severity)
    n = mask.shape[-1]
    spurious = draws.elements(7, n) < share
    rng = 1.0 + 59.0 * draws.elements(8, n)
    azimuth = (2 * draws.elements(9, n) - 1) * math.pi
    elevation = torch.deg2rad(-25.0 + 30.0 * draws.elements(10, n))
    ghost = torch.stack([rng * torch.cos(elevation) * torch.cos(azimuth), rng * torch.cos(elevation) * torch.sin(azimuth),
                         rng * torch.sin(elevation)], dim=-1)
    return _out(torch.where(spurious[..., None], ghost.to(points), points), mask | spurious)


@register_fault("lidar", "noise", f"{_ROBO3D} motion blur / range noise of the sensor: each return moved along its ray "
                "by N(0, sigma), sigma = 0.04, 0.08, 0.15, 0.3, 0.5 m")
def range_noise(scan, severity, draws):
    points, mask = scan
    sigma = by_severity((0.04, 0.08, 0.15, 0.3, 0.5), severity)
    r = _range(points)
    return _out(_along_ray(points, (r + sigma * _gauss(draws.elements(11, mask.shape[-1]))).clamp_min(0.1)), mask)


@register_fault("lidar", "geometry", "motion distortion of a spinning LiDAR without ego-motion compensation (Robo3D's "
                "motion blur; the rolling-shutter of a 10 Hz sweep): a return at azimuth theta is measured "
                "(theta + pi) / 2 pi of a 0.1 s sweep early, at 5 .. 30 m/s and 0.1 .. 0.5 rad/s yaw rate")
def motion_distortion(scan, severity, draws):
    points, mask = scan
    speed, yaw_rate = by_severity(((5.0, 0.1), (10.0, 0.2), (15.0, 0.3), (20.0, 0.4), (30.0, 0.5)), severity)
    direction = torch.where(draws.uniform(12) < 0.5, -1.0, 1.0).view(-1, 1).to(points)  # turning left or right
    azimuth = torch.atan2(points[..., 1], points[..., 0])
    lag = (1.0 - (azimuth + math.pi) / (2 * math.pi)) * 0.1  # seconds before the sweep's end
    angle = direction * yaw_rate * lag
    c, s = torch.cos(angle), torch.sin(angle)
    x = c * points[..., 0] - s * points[..., 1] + speed * lag  # where the sensor was then, seen from its end pose
    y = s * points[..., 0] + c * points[..., 1]
    return _out(torch.stack([x, y, points[..., 2]], dim=-1), mask)


@register_fault("lidar", "loss", f"{_ROBO3D} incomplete echo: returns of dark, low-reflectance objects lost: each "
                "return above the ground dropped with probability 0.2, 0.35, 0.5, 0.65, 0.8")
def incomplete_echo(scan, severity, draws):
    points, mask = scan
    p = by_severity((0.2, 0.35, 0.5, 0.65, 0.8), severity)
    lost = (points[..., 2] > GROUND_Z) & (draws.elements(13, mask.shape[-1]) < p)
    return _out(points, mask & ~lost)


@register_fault("lidar", "loss", f"{_ROBO3D} wet ground: a wet road mirrors the beams away: each ground return "
                "dropped with probability 0.2, 0.35, 0.5, 0.65, 0.8")
def wet_ground(scan, severity, draws):
    points, mask = scan
    p = by_severity((0.2, 0.35, 0.5, 0.65, 0.8), severity)
    lost = (points[..., 2] <= GROUND_Z) & (draws.elements(14, mask.shape[-1]) < p)
    return _out(points, mask & ~lost)


@register_fault("lidar", "occlusion", "partial occlusion of the scan (an object next to the sensor, dirt on its "
                "window; Robo3D's and ROBOSAC's view-blocking faults): a sector of 30 .. 180 degrees at a random "
                "azimuth returns nothing")
def sector_occlusion(scan, severity, draws):
    points, mask = scan
    width = math.radians(by_severity((30.0, 60.0, 90.0, 135.0, 180.0), severity))
    centre = ((2 * draws.uniform(15) - 1) * math.pi).view(-1, 1).to(points)
    azimuth = torch.atan2(points[..., 1], points[..., 0])
    offset = torch.remainder(azimuth - centre + math.pi, 2 * math.pi) - math.pi
    return _out(points, mask & ~(offset.abs() < width / 2))
