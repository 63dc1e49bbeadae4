"""Synthetic event streams with known answers for the frontend tests.

A rotor of ``blades`` blades spinning at Ω fires the pixels its blade edges cross: every pixel of
the disk once per edge passage (an ON event at the leading edge, an OFF at the trailing one), so
the events of a disk arrive at ``area · 2B · Ω/2π`` per second. Events are placed by sampling a
time, then a radius uniform over the disk's area, at the angle the edge reaches at that time.
"""

from __future__ import annotations

import numpy as np
import pytest

from propsense.config import CameraConfig, Motor, VehicleConfig
from propsense.events import EVENT_DTYPE, EventChunk


def rotor_events(rng, centre, radius_px, rpm, blades, t0_us, t1_us, rate_scale=1.0, blade_width_rad=0.35):
    """Events of one rotor over [t0, t1) µs; ``rpm`` a number or a callable of t [s]."""
    dt_grid = 20e-6
    tg = np.arange(t0_us * 1e-6, t1_us * 1e-6 + dt_grid, dt_grid)
    rpm_g = np.array([rpm(t) for t in tg]) if callable(rpm) else np.full(len(tg), float(rpm))
    theta_g = np.concatenate([[0.0], np.cumsum(0.5 * (rpm_g[1:] + rpm_g[:-1]) / 60.0 * 2 * np.pi * dt_grid)])
    theta_g += rng.uniform(0, 2 * np.pi)
    area = np.pi * radius_px**2
    rate = area * 2 * blades * np.mean(rpm_g) / 60.0 * rate_scale
    n = rng.poisson(rate * (t1_us - t0_us) * 1e-6)
    t = np.sort(rng.integers(t0_us, t1_us, n))
    theta = np.interp(t * 1e-6, tg, theta_g)
    b = rng.integers(0, blades, n)
    trailing = rng.random(n) < 0.5
    phi = theta + 2 * np.pi * b / blades - trailing * blade_width_rad
    r = radius_px * np.sqrt(rng.random(n))
    x = np.rint(centre[0] + r * np.cos(phi))
    y = np.rint(centre[1] + r * np.sin(phi))
    ev = np.zeros(n, dtype=EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, (~trailing).astype(np.uint8)
    return ev


def noise_events(rng, rate_hz, width, height, t0_us, t1_us):
    n = rng.poisson(rate_hz * (t1_us - t0_us) * 1e-6)
    ev = np.zeros(n, dtype=EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(t0_us, t1_us, n))
    ev["x"] = rng.integers(0, width, n)
    ev["y"] = rng.integers(0, height, n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


def merge(*streams):
    ev = np.concatenate(streams)
    return ev[np.argsort(ev["t"], kind="stable")]


def quad_stream(rng, centres, rpms, radius_px=22.0, blades=2, duration_s=0.3, noise_hz=20000.0,
                width=640, height=480, t0_us=0):
    """Four (or any number of) rotors plus uniform background noise, in [t0, t0 + duration)."""
    t1 = t0_us + int(round(duration_s * 1e6))
    parts = [rotor_events(rng, c, radius_px, r, blades, t0_us, t1) for c, r in zip(centres, rpms)]
    parts.append(noise_events(rng, noise_hz, width, height, t0_us, t1))
    ev = merge(*parts)
    keep = (ev["x"] < width) & (ev["y"] < height)
    return ev[keep]


def chunks_of(events, chunk_us=10_000, t0_us=0, t1_us=None):
    t1_us = t1_us if t1_us is not None else int(events["t"][-1]) + 1
    edges = np.arange(t0_us, t1_us + chunk_us, chunk_us)
    idx = np.searchsorted(events["t"], edges)
    for k in range(len(edges) - 1):
        if edges[k] >= t1_us:
            break
        yield EventChunk(int(edges[k]), int(edges[k + 1]), events[idx[k] : idx[k + 1]])


@pytest.fixture
def camera():
    return CameraConfig(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)


@pytest.fixture
def vehicle():
    motors = tuple(
        Motor(id=i, position_m=p, spin=s)
        for i, p, s in [(1, (0.18, -0.18, 0.0), "ccw"), (2, (0.18, 0.18, 0.0), "cw"),
                        (3, (-0.18, 0.18, 0.0), "ccw"), (4, (-0.18, -0.18, 0.0), "cw")]
    )
    return VehicleConfig(mass_kg=2.0, thrust_coefficient=1.1e-5, torque_coefficient=1.8e-7, k_roll=1e-4,
                         k_pitch=1e-4, hub_diagonal_m=0.5, propeller_radius_m=0.127, blades=2, motors=motors)


@pytest.fixture
def synth():
    """The generator functions, for tests to compose their own streams."""
    class _S:
        pass

    s = _S()
    s.rotor_events, s.noise_events, s.merge = rotor_events, noise_events, merge
    s.quad_stream, s.chunks_of = quad_stream, chunks_of
    return s
