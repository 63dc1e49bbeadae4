"""Scripted flights: what the target flies, where the observer holds, how gusty it is.

The observer holds 12 m above the ground; the target flies 2–10 m below it. World ENU; with
the observer's yaw 0 the image's right is world −y (south) and the image's down is world −x.
Each scenario's reference is defined for any duration (its pattern repeats).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import PropsenseError
from .observer import ObserverMotionSpec
from .vehicle import QuadrotorParams, x500_with_payload

OBSERVER_ALTITUDE_M = 12.0


def min_jerk_path(t: np.ndarray, knots_t, knots_v, snap: bool = False) -> np.ndarray:
    """Piecewise minimum-jerk interpolation (rest at every knot), held after the last knot.

    ``knots_v`` is (K,) or (K, D); the path repeats with period ``knots_t[-1]`` when
    ``t`` goes beyond it (the last knot must equal the first for a seamless repeat).
    With ``snap`` the pieces are minimum-snap instead (35s⁴ − 84s⁵ + 70s⁶ − 20s⁷): the jerk
    too is zero at every knot, so a dash starts and ends without a step in the tilt rate
    (a minimum-jerk dash demands its largest tilt rate at once, a motor-speed transient).
    """
    kt = np.asarray(knots_t, float)
    kv = np.asarray(knots_v, float)
    period = kt[-1]
    tt = np.mod(t, period) if period > 0 else t
    i = np.clip(np.searchsorted(kt, tt, side="right") - 1, 0, len(kt) - 2)
    s = np.clip((tt - kt[i]) / (kt[i + 1] - kt[i]), 0.0, 1.0)
    h = s**4 * (35 - 84 * s + 70 * s**2 - 20 * s**3) if snap else 10 * s**3 - 15 * s**4 + 6 * s**5
    if kv.ndim == 1:
        return kv[i] + (kv[i + 1] - kv[i]) * h
    return kv[i] + (kv[i + 1] - kv[i]) * h[:, None]


def _sin(t, amp, period, phase=0.0):
    return amp * np.sin(2 * np.pi * t / period + phase)


def _ramp(t, t0=1.0, t1=4.0):
    """Smooth 0→1 between t0 and t1 (so every scenario starts from a hover)."""
    s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


@dataclass(frozen=True)
class Scenario:
    name: str
    summary: str
    path: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # t -> target position (N,3), yaw (N,)
    observer: ObserverMotionSpec = field(default_factory=ObserverMotionSpec)
    turbulence_mps: float = 0.6  # 1σ of the turbulent wind on the target
    mean_wind_mps: tuple[float, float, float] = (1.0, 0.5, 0.0)
    gusts: tuple[tuple[float, float, float, float, float], ...] = ()  # (t0, duration, wx, wy, wz), repeating
    gust_period_s: float = 0.0
    torque_turbulence_nm: float = 0.008
    camera_pitch_deg: float = 0.0  # the observer's camera tilted forward from nadir (camera.camera_mount)
    vehicle: Callable[[], QuadrotorParams] | None = None  # the target's parameters; None: vehicle.x500()


def _below(depth, dx=0.0, dy=0.0):
    return np.array([dx, dy, OBSERVER_ALTITUDE_M - depth])


def _validation(t):
    r = _ramp(t)
    x = r * (_sin(t, 0.9, 14.0) + _sin(t, 0.45, 3.7, 1.0))
    y = r * (_sin(t, 1.0, 9.0, 0.5) + _sin(t, 0.45, 2.9, 2.0))
    depth = 4.5 + r * (_sin(t, 1.0, 11.0) + _sin(t, 0.3, 3.1, 0.3))
    yaw = r * np.deg2rad(25.0) * np.sin(2 * np.pi * t / 17.0)
    p = np.stack([x, y, OBSERVER_ALTITUDE_M - depth], axis=1)
    return p, yaw


def _validation_far(t):
    # tuning only: the far range (6–8.5 m, ~7–10 px disks at 640x360) with slow wandering
    r = _ramp(t)
    x = r * (_sin(t, 0.6, 13.0, 0.7) + _sin(t, 0.25, 4.3))
    y = r * (_sin(t, 0.7, 10.0, 2.1) + _sin(t, 0.2, 3.3, 0.4))
    depth = 7.0 + r * (_sin(t, 1.2, 15.0, 0.5) + _sin(t, 0.3, 5.1))
    p = np.stack([x, y, OBSERVER_ALTITUDE_M - depth], axis=1)
    return p, r * np.deg2rad(15.0) * np.sin(2 * np.pi * t / 19.0)


def _validation_gusty(t):
    # tuning only: a slow 0.5 m box drift 3.8 m below through strong turbulence and gusts
    x = min_jerk_path(t, [0, 2.0, 5.0, 8.0, 11.0, 14.0, 17.0, 20.0], [0, 0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
    y = min_jerk_path(t, [0, 5.0, 8.0, 11.0, 14.0, 17.0, 20.0], [0, 0, 0.5, 0.5, 0.0, 0.0, 0.0])
    p = np.stack([x, y, np.full_like(t, OBSERVER_ALTITUDE_M - 3.8)], axis=1)
    return p, np.zeros_like(t)


def _validation_dash(t):
    # tuning only: diagonal dashes (±1.0 m in x and ±0.8 m in y at once, 1.8 s) 5 m below,
    # with 0.4 m of depth change in each
    knots = [0, 1.5, 3.3, 5.0, 6.8, 8.5, 10.3, 12.0, 13.8]
    x = min_jerk_path(t, knots, [0, 0, 1.0, 1.0, -1.0, -1.0, 0.0, 0.0, 0.0])
    y = min_jerk_path(t, knots, [0, 0, 0.8, 0.8, -0.8, -0.8, 0.8, 0.8, 0.0])
    depth = min_jerk_path(t, knots, [5.0, 5.0, 5.4, 5.4, 5.0, 5.0, 5.4, 5.4, 5.0])
    p = np.stack([x, y, OBSERVER_ALTITUDE_M - depth], axis=1)
    return p, np.zeros_like(t)


def _hover_gusts(t):
    p = np.repeat(_below(4.0)[None, :], len(t), axis=0)
    return p, np.zeros_like(t)


def _lateral_sweep(t):
    r = _ramp(t)
    y = r * _sin(t, 1.5, 8.0)
    p = np.stack([r * _sin(t, 0.2, 16.0), y, np.full_like(t, OBSERVER_ALTITUDE_M - 5.0)], axis=1)
    return p, np.zeros_like(t)


def _aggressive_lateral(t):
    # 3.4 m dashes in 1.9 s; the 0.8 m shifts along x take the 1.4 s holds between them. A dash
    # and a shift at once, or a shorter dash, asked for roll torques that dropped the unloaded
    # motors below the paper's 143 Hz blade passage (137 Hz with 1.7 s dashes and shifts inside)
    y = min_jerk_path(t, [0, 1.0, 2.7, 4.1, 6.0, 7.4, 9.3, 10.7, 12.4], [0, 0, 1.7, 1.7, -1.7, -1.7, 1.7, 1.7, 0])
    x = min_jerk_path(t, [0, 2.7, 4.1, 9.3, 10.7, 12.4], [0, 0, 0.8, 0.8, 0.0, 0.0])
    p = np.stack([x, y, np.full_like(t, OBSERVER_ALTITUDE_M - 4.5)], axis=1)
    return p, np.zeros_like(t)


def _climb_descent(t):
    depth = min_jerk_path(t, [0, 1.0, 5.0, 6.5, 11.0, 12.5, 16.0, 17.5, 20.0],
                          [4.0, 4.0, 8.5, 8.5, 2.5, 2.5, 6.0, 6.0, 4.0])
    r = _ramp(t)
    p = np.stack([r * _sin(t, 0.3, 10.0), r * _sin(t, 0.3, 7.0), OBSERVER_ALTITUDE_M - depth], axis=1)
    return p, np.zeros_like(t)


def _yaw_turns(t):
    yaw = min_jerk_path(t, [0, 1.0, 5.0, 6.0, 10.5, 11.5, 16.5, 17.5, 21.5, 22.5],
                        np.deg2rad([0, 0, 90, 90, -45, -45, 120, 120, 0, 0]))
    r = _ramp(t)
    p = np.stack([r * _sin(t, 0.4, 12.0), r * _sin(t, 0.4, 9.0), np.full_like(t, OBSERVER_ALTITUDE_M - 4.0)],
                 axis=1)
    return p, yaw


def _out_of_frame(t):
    r = _ramp(t)
    y = r * _sin(t, 3.0, 10.0)
    p = np.stack([r * _sin(t, 0.5, 7.0), y, np.full_like(t, OBSERVER_ALTITUDE_M - 4.0)], axis=1)
    return p, np.zeros_like(t)


def _body_occlusion(t):
    # 3 m below and 3.9 m ahead of the observer (53 degrees from nadir, seen through a camera
    # tilted 45 degrees forward); yawing +-45 degrees turns motor 1, then motor 3, behind the
    # body box (along the line of sight), hiding the inner part of that disk
    yaw = min_jerk_path(t, [0, 1.5, 4.0, 6.0, 10.0, 12.0, 14.5, 16.0], np.deg2rad([0, 0, 45, 45, -45, -45, 0, 0]))
    r = _ramp(t)
    x = 3.9 + r * _sin(t, 0.25, 9.0)
    z = OBSERVER_ALTITUDE_M - 3.0 + r * _sin(t, 0.15, 11.0)
    p = np.stack([x, r * _sin(t, 0.3, 7.0), z], axis=1)
    return p, yaw


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario("validation", "target manoeuvres (lateral, vertical, yaw) 3.5–6 m below a near-hovering observer, "
                 "like the paper's validation flight", _validation),
        Scenario("validation_far", "tuning: slow wandering 6–8.5 m below (small disks, depth noise)",
                 _validation_far),
        Scenario("validation_gusty", "tuning: a slow 0.5 m box drift 3.8 m below through turbulence and gusts",
                 _validation_gusty, turbulence_mps=1.0, mean_wind_mps=(-1.5, 1.5, 0.0),
                 gusts=((3.0, 1.0, 0.0, 4.0, 0.0), (8.5, 1.4, -4.0, -2.0, 0.5), (14.0, 0.9, 3.0, 0.0, -1.0)),
                 gust_period_s=20.0, torque_turbulence_nm=0.012),
        Scenario("validation_dash", "tuning: diagonal ±1.0/±0.8 m dashes in 1.8 s with 0.4 m depth steps, 5 m below",
                 _validation_dash),
        Scenario("hover_gusts", "target holds 4 m below the observer through turbulence and strong gusts",
                 _hover_gusts, turbulence_mps=1.2, mean_wind_mps=(2.0, 1.0, 0.0),
                 gusts=((2.0, 1.2, 4.0, 0.0, 0.0), (6.5, 0.8, 0.0, -5.0, 0.0), (10.0, 1.5, -3.0, 3.0, -1.0)),
                 gust_period_s=12.0, torque_turbulence_nm=0.015),
        Scenario("lateral_sweep", "target sweeps side to side ±1.5 m (across the image) 5 m below", _lateral_sweep),
        Scenario("aggressive_lateral", "fast ±1.7 m lateral dashes (about 7 m/s², 35° tilt) 4.5 m below",
                 _aggressive_lateral),
        Scenario("climb_descent", "target climbs and descends: distance 2.5–8.5 m from the camera", _climb_descent),
        Scenario("yaw_turns", "target yaws through ±90–120° turns while holding 4 m below", _yaw_turns),
        Scenario("out_of_frame", "wide ±3 m sweeps 4 m below: propellers leave and re-enter the frame",
                 _out_of_frame),
        Scenario("body_occlusion", "camera tilted 45° forward, target 3 m below and 3.9 m ahead carrying a tall "
                 "payload; yawing ±45° puts a disk behind the body, which hides part of it", _body_occlusion,
                 camera_pitch_deg=45.0, vehicle=x500_with_payload),
    ]
}


def get_scenario(name: str) -> Scenario:
    if name not in SCENARIOS:
        raise PropsenseError(f"unknown scenario '{name}'; choose one of {', '.join(SCENARIOS)} "
                             "(propsense simulate --list)")
    return SCENARIOS[name]


def wind_field(scenario: Scenario, t: np.ndarray, scale: float, rng: np.random.Generator,
               tau_s: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Wind velocity on the target (N, 3) [m/s] and a turbulent torque (N, 3) [N m].

    Mean wind + first-order (Dryden-like) turbulence of correlation time ``tau_s`` + the
    scenario's discrete (1 − cos) gusts; the torque is turbulence on the rotor disks (0.2 s).
    """
    n = len(t)
    dt = t[1] - t[0] if n > 1 else 1e-3

    def colored(std, tau, dims):
        from scipy.signal import lfilter

        a = np.exp(-dt / tau)
        e = rng.standard_normal((n, dims)) * std * np.sqrt(1 - a * a)
        start = rng.standard_normal(dims) * std
        return lfilter([1.0], [1.0, -a], e, axis=0, zi=(start * a)[None, :])[0]

    wind = np.asarray(scenario.mean_wind_mps, float)[None, :] * scale + colored(
        scenario.turbulence_mps * scale, tau_s, 3) * np.array([1.0, 1.0, 0.4])
    if scenario.gusts and scenario.gust_period_s > 0:
        tt = np.mod(t, scenario.gust_period_s)
        for t0, dur, wx, wy, wz in scenario.gusts:
            s = np.clip((tt - t0) / dur, 0.0, 1.0)
            shape = np.where((tt >= t0) & (tt <= t0 + dur), 0.5 * (1 - np.cos(2 * np.pi * s)), 0.0)
            wind += shape[:, None] * np.array([wx, wy, wz]) * scale
    torque = colored(scenario.torque_turbulence_nm * scale, 0.2, 3) * np.array([1.0, 1.0, 0.3])
    return wind, torque


def reference_from_path(scenario: Scenario, t: np.ndarray):
    """The scripted reference (position, velocity, acceleration, yaw, yaw rate) on grid ``t``."""
    from .dynamics import Reference

    p, yaw = scenario.path(t)
    dt = t[1] - t[0]
    v = np.gradient(p, dt, axis=0, edge_order=2)
    a = np.gradient(v, dt, axis=0, edge_order=2)
    yaw_rate = np.gradient(yaw, dt, edge_order=2)
    return Reference(p=p, v=v, a=a, yaw=yaw, yaw_rate=yaw_rate)
