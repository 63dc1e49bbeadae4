"""A flight log directory: ``meta.toml``, the events file, the observer's pose, ground truth.

See README, "Flight-log format", for the files, their columns, units and frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import FlightLogMeta, load_meta
from .errors import FormatError, OutputExistsError, PropsenseError
from .frames import QUATERNION_NORM_TOLERANCE, RigidTransform, quat_to_rotmat, slerp_quat
from .io.tables import check_monotonic, file_line, read_columns

OBSERVER_COLUMNS = ["t_s", "px", "py", "pz", "qx", "qy", "qz", "qw"]
GT_TARGET_COLUMNS = ["t_s", "px", "py", "pz", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "wx", "wy", "wz"]


def gt_rpm_columns(motor_ids) -> list[str]:
    return ["t_s"] + [f"rpm_{i}" for i in motor_ids]


def gt_hubs_columns(motor_ids) -> list[str]:
    cols = ["t_s"]
    for i in motor_ids:
        cols += [f"u_{i}", f"v_{i}"]
    return cols


@dataclass
class PoseTrajectory:
    """A time series of poses T_world_x (positions [m], quaternions scalar last)."""

    t_s: np.ndarray
    p: np.ndarray  # (N, 3)
    q_xyzw: np.ndarray  # (N, 4)

    def covers(self, t_s: float, max_gap_s: float = 0.25) -> bool:
        """True when ``t_s`` lies inside the series with a sample within ``max_gap_s``."""
        if len(self.t_s) == 0 or t_s < self.t_s[0] - 1e-9 or t_s > self.t_s[-1] + 1e-9:
            return False
        i = np.searchsorted(self.t_s, t_s)
        lo = self.t_s[max(i - 1, 0)]
        hi = self.t_s[min(i, len(self.t_s) - 1)]
        return (hi - lo) <= max_gap_s + 1e-9 or min(abs(t_s - lo), abs(hi - t_s)) < 1e-9

    def position_at(self, t_s) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, float))
        return np.stack([np.interp(t, self.t_s, self.p[:, k]) for k in range(3)], axis=1)

    def quat_at(self, t_s) -> np.ndarray:
        return slerp_quat(np.atleast_1d(np.asarray(t_s, float)), self.t_s, self.q_xyzw)

    def transform_at(self, t_s: float) -> RigidTransform:
        """T_world_x at ``t_s`` (linear in position, slerp in rotation)."""
        return RigidTransform(quat_to_rotmat(self.quat_at(t_s)[0]), self.position_at(t_s)[0])


@dataclass
class TargetTruth:
    t_s: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q_xyzw: np.ndarray
    w_body: np.ndarray


@dataclass
class RpmTruth:
    t_s: np.ndarray
    motor_ids: list[int]
    rpm: np.ndarray  # (N, n_motors), columns in motor_ids order


@dataclass
class HubsTruth:
    t_s: np.ndarray
    motor_ids: list[int]
    uv: np.ndarray  # (N, n_motors, 2), NaN where a hub is outside the image or unknown


def _read_timed(path: Path, columns: list[str]) -> dict[str, np.ndarray]:
    cols = read_columns(path, columns)
    check_monotonic(path, cols["t_s"])
    return cols


def _unit_quaternions(path: Path, q: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The quaternions ``q`` (N, 4; columns qx, qy, qz, qw) normalised; among the ``rows`` checked
    (a bool mask: the others are left as they are), one whose norm is off 1 by more than
    ``frames.QUATERNION_NORM_TOLERANCE`` (a zero quaternion, a scaled one) is refused naming its
    line of the file."""
    norm = np.linalg.norm(q, axis=1)
    bad = rows & ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise FormatError(f"row {file_line(path, row)}: the quaternion (qx, qy, qz, qw) has norm "
                          f"{norm[row]:.3g}, not 1; write unit quaternions, scalar last", path)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(rows[:, None], q / norm[:, None], q)


class FlightLog:
    """A flight log directory opened for reading. Files are loaded lazily."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.exists():
            raise PropsenseError("no such flight-log directory", self.root)
        if not self.root.is_dir():
            raise PropsenseError("a flight log is a directory holding meta.toml (see README)", self.root)
        self.meta: FlightLogMeta = load_meta(self.root / "meta.toml")
        self.events_path = self.root / self.meta.events.file
        if not self.events_path.exists():
            raise PropsenseError(
                f"events file '{self.meta.events.file}' named in meta.toml (events.file) does not exist", self.root
            )

    @property
    def name(self) -> str:
        return self.root.name

    def iter_chunks(self, chunk_us: int | None = None, **kwargs):
        """Fixed time chunks of this log's events (see :func:`propsense.io.iter_chunks`)."""
        from .io import iter_chunks
        from .events import DEFAULT_CHUNK_US, SensorSize

        return iter_chunks(
            self.events_path,
            fmt=self.meta.events.format,
            chunk_us=chunk_us or DEFAULT_CHUNK_US,
            sensor=SensorSize(self.meta.camera.width, self.meta.camera.height),
            t_offset_us=self.meta.events.t_offset_us,
            **kwargs,
        )

    def observer(self) -> PoseTrajectory:
        """``observer.csv`` as poses. A row whose position or quaternion has an empty or non-finite
        value (its time has one) is a missing sample: dropped, the pose is interpolated across it,
        and a longer hole is a pose gap (:meth:`PoseTrajectory.covers`). If no row is left, the
        log is refused."""
        path = self.root / "observer.csv"
        cols = _read_timed(path, OBSERVER_COLUMNS)
        p = np.stack([cols["px"], cols["py"], cols["pz"]], axis=1)
        q = np.stack([cols["qx"], cols["qy"], cols["qz"], cols["qw"]], axis=1)
        keep = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
        if not keep.any():
            raise FormatError("no row has a finite pose (position and quaternion)", path)
        q = _unit_quaternions(path, q, keep)
        return PoseTrajectory(cols["t_s"][keep], p[keep], q[keep])

    def has_ground_truth(self) -> bool:
        return (self.root / "gt_target.csv").is_file() and (self.root / "gt_rpm.csv").is_file()

    def require_ground_truth(self) -> None:
        if not self.has_ground_truth():
            raise PropsenseError(
                "this log carries no ground truth (gt_target.csv and gt_rpm.csv); evaluation needs both", self.root
            )

    def target_truth(self) -> TargetTruth:
        path = self.root / "gt_target.csv"
        c = _read_timed(path, GT_TARGET_COLUMNS)
        s = lambda *k: np.stack([c[x] for x in k], axis=1)  # noqa: E731
        q = s("qx", "qy", "qz", "qw")
        q = _unit_quaternions(path, q, np.isfinite(q).all(axis=1))
        return TargetTruth(c["t_s"], s("px", "py", "pz"), s("vx", "vy", "vz"), q, s("wx", "wy", "wz"))

    def rpm_truth(self) -> RpmTruth:
        ids = self.meta.vehicle.motor_ids()
        c = _read_timed(self.root / "gt_rpm.csv", gt_rpm_columns(ids))
        return RpmTruth(c["t_s"], ids, np.stack([c[f"rpm_{i}"] for i in ids], axis=1))

    def hubs_truth(self) -> HubsTruth | None:
        path = self.root / "gt_hubs_px.csv"
        if not path.is_file():
            return None
        ids = self.meta.vehicle.motor_ids()
        c = _read_timed(path, gt_hubs_columns(ids))
        uv = np.stack([np.stack([c[f"u_{i}"], c[f"v_{i}"]], axis=1) for i in ids], axis=1)
        return HubsTruth(c["t_s"], ids, uv)


def prepare_output_dir(path: str | Path, force: bool, marker_files: tuple[str, ...] = ("meta.toml",)) -> Path:
    """Create ``path`` for writing; refuse when it already holds results unless ``force``.

    A directory counts as holding results when any of ``marker_files`` is in it.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputExistsError("exists and is not a directory", path)
    if path.is_dir():
        present = [m for m in marker_files if (path / m).exists()]
        if present and not force:
            raise OutputExistsError(
                f"already holds {present[0]}; choose another directory or pass --force to overwrite", path
            )
    path.mkdir(parents=True, exist_ok=True)
    return path


__all__ = [
    "FlightLog", "PoseTrajectory", "TargetTruth", "RpmTruth", "HubsTruth", "prepare_output_dir",
    "OBSERVER_COLUMNS", "GT_TARGET_COLUMNS", "gt_rpm_columns", "gt_hubs_columns", "FormatError",
]
