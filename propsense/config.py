"""``meta.toml``: the one configuration loader for a flight log.

A flight log's ``meta.toml`` carries the camera, the camera→observer-FCU extrinsics, the
target vehicle's parameters and the events file's name and format. The schema (units in
brackets; frames as in :mod:`propsense.frames`):

.. code-block:: toml

    format_version = 1

    [events]
    file = "events.raw"        # relative to the log directory
    format = "evt3"            # see propsense.io.FORMATS
    t_offset_us = 0            # added to every event t to reach the log clock (see README)

    [camera]
    width = 1280               # [px]
    height = 720               # [px]
    fx = 1030.0                # [px]
    fy = 1030.0
    cx = 640.0
    cy = 360.0
    distortion = [k1, k2, p1, p2, k3]   # OpenCV order, may be all zero

    [extrinsics]               # T_fcu_camera: camera frame -> observer FCU frame
    t_fcu_camera = [0.0, 0.0, -0.08]    # [m]
    q_fcu_camera = [qx, qy, qz, qw]     # Hamilton, scalar last

    [vehicle]
    mass_kg = 2.0
    thrust_coefficient = 1.1e-5         # c_f [N/(rad/s)^2], T_i = c_f Ω_i^2
    torque_coefficient = 1.8e-7         # c_τ [N m/(rad/s)^2], yaw reaction torque per motor
    k_roll = ...                        # ω_x = k_roll (Σ_right Ω² − Σ_left Ω²)  [1/s per (rad/s)²]
    k_pitch = ...                       # ω_y = k_pitch (Σ_front Ω² − Σ_rear Ω²)
    hub_diagonal_m = 0.5                # hub-to-hub distance across the diagonal [m]
    propeller_radius_m = 0.127
    blades = 2
    linear_drag_n_s_m = 0.25            # optional: linear drag k [N/(m/s)], F = −k v; the
                                        # estimators' motion model uses k/m (absent: none, the paper's)

    [[vehicle.motors]]                  # one table per motor, exactly four (a quadrotor)
    id = 1
    position_m = [x, y, z]              # hub position in the body frame (FLU) [m]
    spin = "ccw"                        # seen from above (+z body): "ccw" or "cw"

Every field is checked on load; a missing or ill-typed one raises a
:class:`~propsense.errors.ConfigError` that names the file and the field.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError
from .frames import QUATERNION_NORM_TOLERANCE, RigidTransform, quat_to_rotmat, rotmat_to_quat

META_FORMAT_VERSION = 1


@dataclass(frozen=True)
class CameraConfig:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=float)

    @property
    def focal_px(self) -> float:
        return 0.5 * (self.fx + self.fy)


@dataclass(frozen=True)
class Motor:
    id: int
    position_m: tuple[float, float, float]
    spin: str  # "ccw" or "cw", seen from above

    @property
    def spin_sign(self) -> int:
        """+1 for counter-clockwise about +z body, -1 for clockwise."""
        return 1 if self.spin == "ccw" else -1


@dataclass(frozen=True)
class VehicleConfig:
    mass_kg: float
    thrust_coefficient: float
    torque_coefficient: float
    k_roll: float
    k_pitch: float
    hub_diagonal_m: float
    propeller_radius_m: float
    blades: int
    motors: tuple[Motor, ...]
    linear_drag_n_s_m: float | None = None  # k [N/(m/s)] of F = −k v; None: not known

    @property
    def drag_per_s(self) -> float:
        """κ = k / m [1/s], the drag the estimators' motion model uses (0 when not known)."""
        return 0.0 if self.linear_drag_n_s_m is None else self.linear_drag_n_s_m / self.mass_kg

    def motor_ids(self) -> list[int]:
        return [m.id for m in self.motors]

    def right_motor_ids(self) -> list[int]:
        """Motors on the right of the body (y < 0 in FLU)."""
        return [m.id for m in self.motors if m.position_m[1] < 0]

    def left_motor_ids(self) -> list[int]:
        return [m.id for m in self.motors if m.position_m[1] > 0]

    def front_motor_ids(self) -> list[int]:
        return [m.id for m in self.motors if m.position_m[0] > 0]

    def rear_motor_ids(self) -> list[int]:
        return [m.id for m in self.motors if m.position_m[0] < 0]


@dataclass(frozen=True)
class EventsFileConfig:
    file: str
    format: str
    t_offset_us: int = 0


@dataclass(frozen=True)
class FlightLogMeta:
    camera: CameraConfig
    T_fcu_camera: RigidTransform
    vehicle: VehicleConfig
    events: EventsFileConfig
    extra: dict = field(default_factory=dict)  # free-form tables such as [simulation]


# --------------------------------------------------------------------------- loading


class _Fields:
    """Typed access to one TOML table, raising ConfigError with the dotted field name."""

    def __init__(self, table: Any, prefix: str, path: Path):
        if not isinstance(table, dict):
            raise ConfigError(f"[{prefix}] must be a table", path)
        self.table, self.prefix, self.path = table, prefix, path

    def _name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def get(self, key: str, default: Any = ...):
        if key not in self.table:
            if default is ...:
                raise ConfigError(f"missing field '{self._name(key)}'", self.path)
            return default
        return self.table[key]

    def number(self, key: str, default: Any = ..., positive: bool = False) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"field '{self._name(key)}' must be a finite number, got {v!r}", self.path)
        if positive and v <= 0:
            raise ConfigError(f"field '{self._name(key)}' must be > 0, got {v!r}", self.path)
        return float(v)

    def integer(self, key: str, default: Any = ..., positive: bool = False) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"field '{self._name(key)}' must be an integer, got {v!r}", self.path)
        if positive and v <= 0:
            raise ConfigError(f"field '{self._name(key)}' must be > 0, got {v!r}", self.path)
        return int(v)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        v = self.get(key, default)
        if not isinstance(v, str):
            raise ConfigError(f"field '{self._name(key)}' must be a string, got {v!r}", self.path)
        if choices is not None and v not in choices:
            raise ConfigError(f"field '{self._name(key)}' must be one of {', '.join(choices)}; got {v!r}", self.path)
        return v

    def vector(self, key: str, n: int | None, default: Any = ...) -> tuple[float, ...]:
        v = self.get(key, default)
        ok = isinstance(v, (list, tuple)) and all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in v
        )
        if not ok or (n is not None and len(v) != n):
            size = f"{n} " if n is not None else ""
            raise ConfigError(f"field '{self._name(key)}' must be a list of {size}numbers, got {v!r}", self.path)
        return tuple(float(e) for e in v)

    def sub(self, key: str) -> "_Fields":
        return _Fields(self.get(key), self._name(key), self.path)


def split_assignment(item: str, names, option: str) -> tuple[str, str]:
    """``NAME=VALUE`` from a command-line option (``--param``, ``--measure-param``,
    ``--noise-param``) as (name, value text), both stripped; a :class:`ConfigError` naming
    ``option`` and listing the accepted ``names`` when it is not of that form or the name is unknown."""
    name, sep, text = item.partition("=")
    name = name.strip()
    if not sep or name not in names:
        raise ConfigError(f"{option} {item!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(names))}")
    return name, text.strip()


def parse_meta(data: dict, path: Path) -> FlightLogMeta:
    """Validate a parsed meta.toml mapping into a :class:`FlightLogMeta`."""
    root = _Fields(data, "", path)
    version = root.integer("format_version", META_FORMAT_VERSION)
    if version != META_FORMAT_VERSION:
        raise ConfigError(f"format_version {version} is not supported (this propsense reads {META_FORMAT_VERSION})", path)

    ev = root.sub("events")
    events = EventsFileConfig(
        file=ev.string("file"), format=ev.string("format"), t_offset_us=ev.integer("t_offset_us", 0)
    )

    cam = root.sub("camera")
    camera = CameraConfig(
        width=cam.integer("width", positive=True),
        height=cam.integer("height", positive=True),
        fx=cam.number("fx", positive=True),
        fy=cam.number("fy", positive=True),
        cx=cam.number("cx"),
        cy=cam.number("cy"),
        distortion=cam.vector("distortion", None, [0.0] * 5),
    )
    if len(camera.distortion) not in (4, 5, 8, 12, 14):
        raise ConfigError("field 'camera.distortion' must have 4, 5, 8, 12 or 14 OpenCV coefficients", path)

    ext = root.sub("extrinsics")
    q = np.asarray(ext.vector("q_fcu_camera", 4))
    if not abs(np.linalg.norm(q) - 1.0) < QUATERNION_NORM_TOLERANCE:
        raise ConfigError("field 'extrinsics.q_fcu_camera' must be a unit quaternion [qx, qy, qz, qw]", path)
    T_fcu_camera = RigidTransform(quat_to_rotmat(q), np.asarray(ext.vector("t_fcu_camera", 3)))

    veh = root.sub("vehicle")
    motors_raw = veh.get("motors")
    if not isinstance(motors_raw, list) or not motors_raw:
        raise ConfigError("field 'vehicle.motors' must be a list of [[vehicle.motors]] tables", path)
    motors = []
    for i, m in enumerate(motors_raw):
        mf = _Fields(m, f"vehicle.motors[{i}]", path)
        motors.append(
            Motor(
                id=mf.integer("id", positive=True),
                position_m=mf.vector("position_m", 3),
                spin=mf.string("spin", choices=("ccw", "cw")),
            )
        )
    if len({m.id for m in motors}) != len(motors):
        raise ConfigError("field 'vehicle.motors' has duplicate motor ids", path)
    if len(motors) != 4:
        # the tracker's propeller IDs are 1-4 and the hub geometry is the quadrotor's square
        raise ConfigError(f"field 'vehicle.motors' has {len(motors)} [[vehicle.motors]] tables; propsense models "
                          "a quadrotor: give exactly 4", path)
    vehicle = VehicleConfig(
        mass_kg=veh.number("mass_kg", positive=True),
        thrust_coefficient=veh.number("thrust_coefficient", positive=True),
        torque_coefficient=veh.number("torque_coefficient"),
        k_roll=veh.number("k_roll"),
        k_pitch=veh.number("k_pitch"),
        hub_diagonal_m=veh.number("hub_diagonal_m", positive=True),
        propeller_radius_m=veh.number("propeller_radius_m", positive=True),
        blades=veh.integer("blades", positive=True),
        motors=tuple(sorted(motors, key=lambda m: m.id)),
        linear_drag_n_s_m=None if "linear_drag_n_s_m" not in veh.table else veh.number("linear_drag_n_s_m"),
    )
    if vehicle.linear_drag_n_s_m is not None and vehicle.linear_drag_n_s_m < 0:
        raise ConfigError(f"field 'vehicle.linear_drag_n_s_m' must be >= 0, got {vehicle.linear_drag_n_s_m!r}", path)
    known = {"format_version", "events", "camera", "extrinsics", "vehicle"}
    extra = {k: v for k, v in data.items() if k not in known}
    return FlightLogMeta(camera=camera, T_fcu_camera=T_fcu_camera, vehicle=vehicle, events=events, extra=extra)


def load_meta(path: str | Path) -> FlightLogMeta:
    """Read and validate ``meta.toml`` (a file, or a log directory containing one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "meta.toml"
    if not path.is_file():
        raise ConfigError("no meta.toml here; a flight log directory needs one (see README, 'Flight-log format')", path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"not valid TOML: {exc}", path) from None
    return parse_meta(data, path)


def meta_to_dict(meta: FlightLogMeta) -> dict:
    """The inverse of :func:`parse_meta`: a mapping ready for ``tomli_w.dump``."""
    c, v = meta.camera, meta.vehicle
    out = {
        "format_version": META_FORMAT_VERSION,
        "events": {"file": meta.events.file, "format": meta.events.format, "t_offset_us": meta.events.t_offset_us},
        "camera": {
            "width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "distortion": list(c.distortion),
        },
        "extrinsics": {
            "t_fcu_camera": [float(x) for x in meta.T_fcu_camera.t],
            "q_fcu_camera": [float(x) for x in rotmat_to_quat(meta.T_fcu_camera.R)],
        },
        "vehicle": {
            "mass_kg": v.mass_kg, "thrust_coefficient": v.thrust_coefficient,
            "torque_coefficient": v.torque_coefficient, "k_roll": v.k_roll, "k_pitch": v.k_pitch,
            "hub_diagonal_m": v.hub_diagonal_m, "propeller_radius_m": v.propeller_radius_m, "blades": v.blades,
            "motors": [{"id": m.id, "position_m": list(m.position_m), "spin": m.spin} for m in v.motors],
        },
    }
    if v.linear_drag_n_s_m is not None:
        out["vehicle"]["linear_drag_n_s_m"] = v.linear_drag_n_s_m
    out.update(meta.extra)
    return out


def write_meta(meta: FlightLogMeta, path: str | Path) -> None:
    import tomli_w

    Path(path).write_bytes(tomli_w.dumps(meta_to_dict(meta)).encode("utf-8"))
