"""How a vehicle (or walker) moves along a :class:`~odoviz_server.demo.world.Route` in time.

A :class:`Drive` maps time to arc length: a speed profile limited by a top speed, lateral
acceleration in corners and longitudinal acceleration, with stops (the vehicle waits ``dwell``
seconds at an arc length). :func:`sample_drive` turns it into poses at any timestamps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from odoviz_server.demo.world import Route


@dataclass(frozen=True)
class Stop:
    """The vehicle comes to rest at ``s_m`` metres along the route and waits ``dwell_s`` seconds."""

    s_m: float
    dwell_s: float


@dataclass(frozen=True)
class Drive:
    """Arc length as a piecewise-linear function of time.

    Attributes:
        route: the route driven.
        t_s: (G,) strictly increasing knot times, seconds from the start.
        s_m: (G,) non-decreasing arc length at the knots, metres (equal across a stop).
    """

    route: Route
    t_s: np.ndarray
    s_m: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def s_at(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) arc length at times ``t_s`` (N,), clamped to the route."""
        return np.interp(t_s, self.t_s, self.s_m)


def speed_profile(route: Route, stops: Sequence[Stop], v_max: float, a_lat: float = 2.0,
                  a_lon: float = 1.2, smooth_m: float = 6.0) -> np.ndarray:
    """(P,) speed in m/s at the route's samples: the fastest profile within the limits.

    Args:
        route: the route.
        stops: where the speed must be zero (the start and end always are).
        v_max: top speed, m/s.
        a_lat: largest lateral acceleration in corners, v²·|κ| ≤ a_lat, m/s².
        a_lon: largest acceleration and deceleration, m/s².
        smooth_m: the curvature is averaged over this length first (the fillet joins are abrupt).
    """
    ds = float(np.median(np.diff(route.s_m)))
    k = max(int(round(smooth_m / ds)), 1)
    kappa = np.convolve(np.abs(route.curvature), np.ones(k) / k, mode="same")
    v = np.minimum(v_max, np.sqrt(a_lat / np.maximum(kappa, 1e-6)))
    v[[0, -1]] = 0.0
    for stop in stops:
        v[int(np.searchsorted(route.s_m, stop.s_m))] = 0.0
    steps = np.diff(route.s_m)
    # Forward pass limits acceleration, backward pass limits braking (v² grows by 2·a·ds at most).
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * a_lon * steps[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * a_lon * steps[i]))
    return v


def make_drive(route: Route, stops: Sequence[Stop], v_max: float, *, start_wait_s: float = 0.0,
               end_wait_s: float = 0.0, a_lat: float = 2.0, a_lon: float = 1.2) -> Drive:
    """A :class:`Drive` of ``route`` with its speed profile, the stops' dwells, and waits at both ends."""
    v = speed_profile(route, stops, v_max, a_lat, a_lon)
    mean_v = np.maximum((v[:-1] + v[1:]) / 2, 1e-3)
    t = np.concatenate([[0.0], np.cumsum(np.diff(route.s_m) / mean_v)]) + start_wait_s
    s = route.s_m.copy()
    # Each dwell is a second knot at the same arc length, later by dwell_s; all later knots shift.
    for stop in sorted(stops, key=lambda st: -st.s_m):
        i = int(np.searchsorted(route.s_m, stop.s_m))
        t = np.concatenate([t[: i + 1], t[i:] + stop.dwell_s])
        s = np.concatenate([s[: i + 1], s[i:]])
    if start_wait_s > 0:
        t, s = np.concatenate([[0.0], t]), np.concatenate([[0.0], s])
    if end_wait_s > 0:
        t, s = np.concatenate([t, [t[-1] + end_wait_s]]), np.concatenate([s, [s[-1]]])
    return Drive(route=route, t_s=t, s_m=s)


@dataclass(frozen=True)
class Lateral:
    """Offset of the vehicle to the right of the centreline: ``base_m + amp_m·sin(2π·s/wavelength_m + phase)``."""

    base_m: float = 0.0
    amp_m: float = 0.0
    wavelength_m: float = 300.0
    phase: float = 0.0

    def at(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Offset (N,) in metres and its slope d offset / ds (N,) at arc lengths ``s_m``."""
        w = 2 * np.pi / self.wavelength_m
        arg = w * np.asarray(s_m) + self.phase
        return self.base_m + self.amp_m * np.sin(arg), self.amp_m * w * np.cos(arg)


@dataclass(frozen=True)
class Poses:
    """Poses sampled from a drive.

    Attributes:
        xy_m: (N, 2) east, north in the world frame, metres.
        heading_rad: (N,) clockwise from north, [0, 2π).
        s_m: (N,) arc length along the route, metres.
        speed_mps: (N,) ground speed, m/s.
        lat_acc_mps2: (N,) lateral acceleration v²·κ, m/s², positive turning right.
    """

    xy_m: np.ndarray
    heading_rad: np.ndarray
    s_m: np.ndarray
    speed_mps: np.ndarray
    lat_acc_mps2: np.ndarray


def sample_drive(drive: Drive, t_s: np.ndarray, lateral: Lateral = Lateral()) -> Poses:
    """Poses of ``drive`` at times ``t_s`` (N,) seconds, offset sideways by ``lateral``."""
    s = drive.s_at(t_s)
    xy, heading = drive.route.at(s)
    offset, slope = lateral.at(s)
    right = np.column_stack([np.cos(heading), -np.sin(heading)])
    xy = xy + right * offset[:, None]
    heading = np.mod(heading + np.arctan(slope), 2 * np.pi)
    # Speed from the knots (exact for the piecewise-linear s(t)); curvature from the route.
    seg = np.clip(np.searchsorted(drive.t_s, t_s, side="right") - 1, 0, len(drive.t_s) - 2)
    speed = (drive.s_m[seg + 1] - drive.s_m[seg]) / (drive.t_s[seg + 1] - drive.t_s[seg])
    kappa = np.interp(s, drive.route.s_m, drive.route.curvature)
    return Poses(xy_m=xy, heading_rad=heading, s_m=s, speed_mps=speed, lat_acc_mps2=speed ** 2 * kappa)


def smooth_noise(rng: np.random.Generator, n: int, sigma: float, corr_samples: float) -> np.ndarray:
    """(n,) zero-mean noise of standard deviation ``sigma`` that wanders smoothly over about
    ``corr_samples`` samples, like the error of a filtered GPS/INS solution: white noise convolved
    with a Gaussian kernel, so neither the values nor their differences jump between samples."""
    width = max(corr_samples / 2.0, 0.5)
    half = int(np.ceil(3 * width))
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    x = np.convolve(rng.normal(0.0, 1.0, n + 2 * half), kernel / np.linalg.norm(kernel), mode="valid")
    return x * sigma
