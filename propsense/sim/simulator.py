"""``simulate``: a whole flight log (events, meta.toml, observer pose, ground truth) from a scenario."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import EventsFileConfig, FlightLogMeta, write_meta
from ..errors import PropsenseError
from ..events import SensorSize
from ..flightlog import GT_TARGET_COLUMNS, OBSERVER_COLUMNS, gt_hubs_columns, gt_rpm_columns, prepare_output_dir
from ..frames import rotmat_to_quat
from .camera import camera_mount, default_camera, project
from .dynamics import PHYSICS_DT_S, ControllerGains, FlightTrajectory, fly, hover_state
from .ground import make_ground
from .observer import ObserverMotion, ObserverMotionSpec
from .render import EventRenderer
from .scenarios import Scenario, get_scenario, reference_from_path, wind_field
from .sensor import NOISE_LEVELS, noise_profile
from .vehicle import QuadrotorParams, vehicle_config, x500

EVENTS_FILE = "events.raw"
GROUND_TRUTH_RATE_HZ = 200.0
MAX_DURATION_S = 600.0  # the 1 kHz trajectory (about 170 B per step) is held whole


@dataclass
class SimulationSummary:
    path: Path
    scenario: str
    seed: int
    noise: str
    duration_s: float
    events: int
    wall_time_s: float
    target_events: int = 0
    ground_events: int = 0
    noise_events: int = 0
    rpm_min: float = float("nan")
    rpm_max: float = float("nan")

    @property
    def event_rate(self) -> float:
        """Events per second of simulated time."""
        return self.events / self.duration_s if self.duration_s > 0 else 0.0

    @property
    def throughput(self) -> float:
        """Events generated per second of wall time."""
        return self.events / self.wall_time_s if self.wall_time_s > 0 else 0.0


def rate_gains_from_physics(params: QuadrotorParams) -> tuple[float, float]:
    """k_roll, k_pitch of the paper's ω = k · (differential of Ω²), from the physics.

    With rotational damping k_ω, Euler's equation I ω̇ = τ − k_ω ω settles at ω = τ / k_ω
    (the steady state of the paper's Eq. 6, ω̇ = −β ω + τ/I with β = k_ω/I). The torque of a
    right−left differential d = Σ_right Ω² − Σ_left Ω² is τ_x = −c_f l_y d (right motors have
    y < 0), so k_roll = −c_f l_y / k_ω; front−rear gives τ_y = −c_f l_x d, k_pitch = −c_f l_x / k_ω.
    Both negative in FLU: more thrust on the right raises the right side (ω_x < 0), more
    thrust in front raises the nose (ω_y < 0).
    """
    r = np.abs(params.positions_from_com())
    l_y, l_x = float(r[:, 1].mean()), float(r[:, 0].mean())
    cf, kw = params.thrust_coefficient, params.drag_rotational
    return -cf * l_y / kw, -cf * l_x / kw


def _check_args(scenario: str, duration_s, seed, resolution, noise: str) -> Scenario:
    sc = get_scenario(scenario)
    try:
        d = float(duration_s)
    except (TypeError, ValueError):
        raise PropsenseError(f"duration must be a number of seconds, got {duration_s!r}") from None
    if not math.isfinite(d) or d <= 0:
        raise PropsenseError(f"duration must be a positive number of seconds, got {duration_s!r}")
    if d < 1e-3:
        raise PropsenseError(f"duration must be at least 0.001 s (one physics step), got {duration_s!r}")
    if d > MAX_DURATION_S:
        raise PropsenseError(f"duration {d:g} s is longer than the {MAX_DURATION_S:g} s a simulation may run")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise PropsenseError(f"seed must be a non-negative integer, got {seed!r}")
    w, h = resolution
    if not (isinstance(w, (int, np.integer)) and isinstance(h, (int, np.integer))) or not (
            32 <= w <= 4096 and 32 <= h <= 4096):
        raise PropsenseError(f"resolution must be WxH with 32 <= W, H <= 4096, got {w}x{h}")
    if noise not in NOISE_LEVELS:
        raise PropsenseError(f"unknown noise level '{noise}'; choose one of {', '.join(NOISE_LEVELS)}")
    return sc


@dataclass
class SimulatedFlight:
    """Everything the renderer and the ground-truth writers need (before any file is written)."""

    scenario: Scenario
    params: QuadrotorParams
    trajectory: FlightTrajectory
    observer: ObserverMotion
    renderer: EventRenderer
    duration_s: float


def _streams(seed: int) -> list[np.random.Generator]:
    """Independent generators for the wind, the observer, the ground and the sensor."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(4)]


def fly_scenario(scenario: str | Scenario = "validation", duration_s: float = 20.0, seed: int = 0,
                 noise: str = "paper", params: QuadrotorParams | None = None) -> FlightTrajectory:
    """The target's flight alone (dynamics and controller, no rendering): what ``build_flight`` flies."""
    sc = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
    params = params or (sc.vehicle() if sc.vehicle is not None else x500())
    rng_wind = _streams(seed)[0]
    n = int(math.ceil(duration_s / PHYSICS_DT_S)) + 3
    t = np.arange(n) * PHYSICS_DT_S
    ref = reference_from_path(sc, t)
    wind, torque = wind_field(sc, t, noise_profile(noise).motion_scale, rng_wind)
    return fly(params, ref, wind, torque, ControllerGains(), PHYSICS_DT_S, hover_state(params, ref.p[0], ref.yaw[0]))


def build_flight(scenario: str | Scenario = "validation", duration_s: float = 20.0, seed: int = 0,
                 resolution=(1280, 720), noise: str = "paper", observer_still: bool = False,
                 with_target: bool = True, params: QuadrotorParams | None = None) -> SimulatedFlight:
    """Fly the scenario's dynamics and set up the renderer (no file is written)."""
    sc = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
    params = params or (sc.vehicle() if sc.vehicle is not None else x500())
    prof = noise_profile(noise)
    _, rng_obs, rng_ground, rng_sensor = _streams(seed)
    traj = fly_scenario(sc, duration_s, seed, noise, params)
    spec = sc.observer
    if observer_still:
        spec = ObserverMotionSpec(**{**spec.__dict__, "still": True})
    obs = ObserverMotion.create(spec, prof.motion_scale, rng_obs)
    cam = default_camera(tuple(int(v) for v in resolution))
    renderer = EventRenderer(cam, camera_mount(sc.camera_pitch_deg), params, traj if with_target else None, obs,
                             make_ground(rng_ground), prof, rng_sensor)
    return SimulatedFlight(sc, params, traj, obs, renderer, float(duration_s))


def _ground_truth_tables(flight: SimulatedFlight) -> dict[str, tuple[list[str], np.ndarray]]:
    r = flight.renderer
    traj = flight.trajectory
    step = max(1, int(round(1.0 / (GROUND_TRUTH_RATE_HZ * traj.dt_s))))
    n_out = int(math.floor(flight.duration_s / (traj.dt_s * step) + 1e-9)) + 1
    idx = np.arange(n_out) * step
    t = traj.t_s[idx]
    R_wb, p_c = r.target_pose(t)
    com = np.asarray(flight.params.com_offset_m, float)
    w = traj.w_body[idx]
    v_c = traj.v[idx] - np.einsum("kij,kj->ki", R_wb, np.cross(w, com))
    q = traj.q_xyzw[idx]
    target = np.column_stack([t, p_c, v_c, q, w])
    ids = [1, 2, 3, 4]
    rpm = np.column_stack([t, traj.rpm[idx]])
    p_obs, R_obs = flight.observer.pose(t)
    observer = np.column_stack([t, p_obs, rotmat_to_quat(R_obs)])
    R_wc, o_wc = r.camera_pose(t)
    hubs_b = np.asarray(flight.params.motor_positions, float).copy()
    hubs_b[:, 2] = flight.params.geometry.rotor_z
    # every row's hubs in one projection (a per-row loop dominated the tables of a long flight)
    Pw = np.einsum("kij,mj->kmi", R_wb, hubs_b) + p_c[:, None, :]
    Pc = np.einsum("kmi,kij->kmj", Pw - o_wc[:, None, :], R_wc)
    uv, _ = project(r.cam, Pc.reshape(-1, 3))
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < r.cam.width - 0.5) & (uv[:, 1] >= -0.5) & (
        uv[:, 1] < r.cam.height - 0.5)
    uv[~inside] = np.nan
    uv_all = uv.reshape(len(t), 4, 2)
    hubs = np.column_stack([t, uv_all.reshape(len(t), 8)])
    return {
        "gt_target.csv": (GT_TARGET_COLUMNS, target),
        "gt_rpm.csv": (gt_rpm_columns(ids), rpm),
        "observer.csv": (OBSERVER_COLUMNS, observer),
        "gt_hubs_px.csv": (gt_hubs_columns(ids), hubs),
    }


def _write_csv(path: Path, columns: list[str], data: np.ndarray) -> None:
    """A ground-truth table: header, then every value as ``%.9g`` and NaN as an empty field.

    The same bytes as ``pandas.DataFrame.to_csv(index=False, float_format="%.9g")``, about
    ten times faster (pandas formats cell by cell through several layers).
    """
    lines = [",".join(columns)]
    for row in np.asarray(data, dtype=float).tolist():
        lines.append(",".join("" if v != v else "%.9g" % v for v in row))
    path.write_text("\n".join(lines) + "\n")


def simulate(out_dir, scenario: str = "validation", duration_s: float = 20.0, seed: int = 0,
             resolution=(1280, 720), noise: str = "paper", force: bool = False,
             progress: bool = True) -> SimulationSummary:
    """Simulate a flight and write it as a flight log in ``out_dir`` (see README, "Simulator").

    Deterministic for a given (scenario, duration, seed, resolution, noise): the same
    arguments give the same bytes.
    """
    from ..io import open_writer

    wall0 = time.perf_counter()
    sc = _check_args(scenario, duration_s, seed, tuple(resolution), noise)
    out = prepare_output_dir(out_dir, force)
    flight = build_flight(sc, float(duration_s), int(seed), tuple(resolution), noise)
    r = flight.renderer
    k_roll, k_pitch = rate_gains_from_physics(flight.params)
    meta = FlightLogMeta(
        camera=r.cam, T_fcu_camera=r.T_fc, vehicle=vehicle_config(flight.params, k_roll, k_pitch),
        events=EventsFileConfig(file=EVENTS_FILE, format="evt3", t_offset_us=0),
        extra={"simulation": {
            "scenario": sc.name, "seed": int(seed), "noise": noise, "duration_s": float(duration_s),
            "resolution": [int(resolution[0]), int(resolution[1])], "generator": "propsense.sim",
            "ground_truth_rate_hz": GROUND_TRUTH_RATE_HZ,
            "k_roll_pitch_derivation": "steady state of I w' = tau - k_w w: k = -c_f l / k_w",
            "rotational_damping_nms": flight.params.drag_rotational,
        }},
    )
    duration_us = int(round(float(duration_s) * 1e6))
    total = 0
    events_path = out / EVENTS_FILE
    bar = None
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn(f"simulate {sc.name}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                       TextColumn("{task.fields[ev]}"), TimeRemainingColumn(), transient=True)
        task = bar.add_task("sim", total=duration_us, ev="")
        bar.start()

    def tick(t_us):
        if bar is not None:
            bar.update(task, completed=t_us, ev=f"{total / 1e6:.1f} Mev")

    try:
        with open_writer(events_path, "evt3", SensorSize(r.cam.width, r.cam.height)) as writer:
            for chunk in r.stream(duration_us, tick):
                writer.write(chunk)
                total += len(chunk)
    finally:
        if bar is not None:
            bar.stop()
    for name, (cols, data) in _ground_truth_tables(flight).items():
        _write_csv(out / name, cols, data)
    write_meta(meta, out / "meta.toml")
    rpm = flight.trajectory.rpm[: int(duration_us / 1000) + 1]
    return SimulationSummary(
        path=out, scenario=sc.name, seed=int(seed), noise=noise, duration_s=float(duration_s), events=total,
        wall_time_s=time.perf_counter() - wall0, target_events=r.stats.target_events,
        ground_events=r.stats.ground_events, noise_events=r.stats.noise_events, rpm_min=float(rpm.min()),
        rpm_max=float(rpm.max()),
    )
