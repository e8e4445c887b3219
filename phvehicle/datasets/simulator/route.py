"""The road: altitude and grade, speed limits, curves, stops, and the driver's speed plan."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from phvehicle.datasets.simulator.parameters import GRID_M, MAX_DESIRED_MPS, Driver


@dataclass
class Route:
    """The road on a 1 m grid plus the stop list."""

    length_m: float
    alt: np.ndarray  # h(s) [m]
    grade: np.ndarray  # dh/ds [-]
    v_limit: np.ndarray  # posted limit x per-segment driver factor [m/s] (before calibration)
    v_curve: np.ndarray  # curve / yield speed cap [m/s]
    stops: np.ndarray  # stop positions [m]
    waits: np.ndarray  # standstill time at each stop [s]
    stop_decel: np.ndarray  # deceleration the driver plans for each stop [m/s^2]
    hold_bar: np.ndarray  # brake pressure held while standing [bar]
    speed_factor: float = 1.0  # calibrated free-flow speed / posted limit




def _smooth_noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """Unit-RMS Gaussian-smoothed white noise on the grid (sigma in grid cells)."""
    x = gaussian_filter1d(rng.standard_normal(n), sigma, mode="reflect")
    return x / max(float(np.sqrt(np.mean(x**2))), 1e-12)


def _flat_window(s: np.ndarray, centres: np.ndarray, half_width: float) -> np.ndarray:
    """1 far from every centre, 0 at each centre, smooth in between: prod(1 - exp(-(d/w)^4))."""
    w = np.ones_like(s)
    for c in centres:
        lo, hi = np.searchsorted(s, [c - 4 * half_width, c + 4 * half_width])
        d = (s[lo:hi] - c) / half_width
        w[lo:hi] *= -np.expm1(-(d**4))
    return w


def _altitude(rng: np.random.Generator, s: np.ndarray, flat_at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth hilly altitude h(s) and grade dh/ds; |grade| peaks near 7 %, flat at intersections."""
    n = s.size
    # Altitude components of 350 m, 1.2 km and 3 km correlation length, weighted so that each adds a
    # comparable share of grade (the grade of a component scales with amplitude / length).
    shape = sum(w * _smooth_noise(rng, n, sig) for w, sig in ((1.0, 350.0), (2.5, 1200.0), (5.0, 3000.0)))
    grade = np.gradient(shape, GRID_M)
    grade *= float(rng.uniform(0.066, 0.072)) / float(np.max(np.abs(grade)))
    grade *= _flat_window(s, flat_at, 150.0)
    alt = float(rng.uniform(150.0, 450.0)) + np.concatenate(([0.0], np.cumsum(0.5 * (grade[1:] + grade[:-1]))))
    return alt, grade


def _speed_limits(rng: np.random.Generator, s: np.ndarray) -> np.ndarray:
    """Posted limits (50/70/90/110 km/h segments) times a per-segment driver factor, in m/s."""
    out = np.empty_like(s)
    pos = 0.0
    while pos < s[-1] + 1.0:
        length = float(rng.uniform(600.0, 3500.0))
        kmh = float(rng.choice([50.0, 70.0, 90.0, 110.0], p=[0.08, 0.25, 0.55, 0.12]))
        if kmh == 50.0:
            length = float(rng.uniform(400.0, 1200.0))  # a village crossing
        lo, hi = np.searchsorted(s, [pos, pos + length])
        out[lo:hi] = kmh / 3.6 * float(rng.uniform(0.96, 1.04))
        pos += length
    jitter = 1.0 + 0.025 * _smooth_noise(rng, s.size, 250.0)  # the driver does not hold speed exactly
    return out * jitter


def _curve_caps(rng: np.random.Generator, s: np.ndarray, a_lat: float) -> np.ndarray:
    """Speed caps from curves (v = sqrt(a_lat R)) and give-way intersections (25-40 km/h)."""
    cap = np.full_like(s, np.inf)
    pos = float(rng.uniform(300.0, 900.0))
    while pos < s[-1]:
        radius = float(np.exp(rng.uniform(np.log(60.0), np.log(800.0))))
        length = float(rng.uniform(40.0, 180.0))
        v_c = math.sqrt(a_lat * float(rng.uniform(0.85, 1.15)) * radius)
        lo, hi = np.searchsorted(s, [pos, pos + length])
        cap[lo:hi] = np.minimum(cap[lo:hi], v_c)
        pos += length + 150.0 + float(rng.exponential(800.0))
    pos = float(rng.uniform(1500.0, 5000.0))
    while pos < s[-1]:
        lo, hi = np.searchsorted(s, [pos, pos + 20.0])
        cap[lo:hi] = np.minimum(cap[lo:hi], float(rng.uniform(25.0, 40.0)) / 3.6)
        pos += float(rng.uniform(2500.0, 6000.0))
    return cap


def make_route(rng: np.random.Generator, length_m: float, driver: Driver) -> Route:
    """An extra-urban route: hills, speed-limit segments, curves, give-ways and full stops."""
    s = np.arange(0.0, length_m + GRID_M, GRID_M)
    gaps = rng.uniform(2500.0, 6000.0, size=int(length_m / 2500.0) + 2)
    gaps[0] = rng.uniform(1200.0, 3000.0)
    stops = np.cumsum(gaps)
    stops = stops[stops < length_m - 500.0]
    alt, grade = _altitude(rng, s, np.concatenate(([0.0], stops)))
    return Route(
        length_m=float(s[-1]), alt=alt, grade=grade, v_limit=_speed_limits(rng, s),
        v_curve=_curve_caps(rng, s, driver.lateral_accel_mps2), stops=stops,
        waits=rng.uniform(2.0, 12.0, size=stops.size), stop_decel=rng.uniform(1.1, 1.7, size=stops.size),
        hold_bar=rng.uniform(6.0, 12.0, size=stops.size + 1),
    )


def _shape_profile(v_cap: np.ndarray, a_dec: float, a_acc: float) -> np.ndarray:
    """Speed plan under v_cap reachable with bounded deceleration (backward) and acceleration (forward).

    v(s)^2 = min over s' >= s of (v_cap(s')^2 + 2 a_dec (s' - s)), and the mirror image forward; both
    are cumulative minima, so the whole profile is vectorised.
    """
    s = np.arange(v_cap.size) * GRID_M
    v2 = np.minimum(v_cap, 80.0) ** 2
    back = np.minimum.accumulate((v2 + 2.0 * a_dec * s)[::-1])[::-1] - 2.0 * a_dec * s
    fwd = np.minimum.accumulate(v2 - 2.0 * a_acc * s) + 2.0 * a_acc * s
    return np.sqrt(np.maximum(np.minimum(back, fwd), 0.0))


def speed_plan(route: Route, driver: Driver, factor: float) -> np.ndarray:
    """The driver's desired speed v_ref(s) without the stops [m/s]."""
    cap = np.minimum(np.minimum(route.v_limit * factor, MAX_DESIRED_MPS), route.v_curve)
    return _shape_profile(cap, driver.anticipation_decel_mps2, driver.anticipation_accel_mps2)


def _predicted_distance(route: Route, driver: Driver, factor: float, seconds: float) -> float:
    """Distance covered in `seconds` if the plan (with stops) were tracked exactly."""
    cap = np.minimum(np.minimum(route.v_limit * factor, MAX_DESIRED_MPS), route.v_curve)
    idx = np.round(route.stops / GRID_M).astype(np.int64)
    cap[idx] = 0.0
    cap[0] = 0.0
    v = _shape_profile(cap, float(np.mean(route.stop_decel)), 0.8 * driver.max_accel_mps2)
    dt = GRID_M / np.maximum(v, 0.3)
    dt[idx] += route.waits + driver.engage_time_s + 1.0
    t = np.cumsum(dt) * 1.02  # tracking lag and gear shifts make the real drive slightly slower
    return float(np.interp(seconds, t, np.arange(v.size) * GRID_M))


def calibrate_speed_factor(route: Route, driver: Driver, seconds: float, target_m: float) -> float:
    """Free-flow speed factor (0.9-1.1) that makes the drive cover about `target_m` in `seconds`."""
    lo, hi = 0.9, 1.1
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        if _predicted_distance(route, driver, mid, seconds) < target_m:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)

