"""Ground truth aligned to arbitrary times: target state, hub pixels, depth, distance.

All truth is interpolated to the query times (linear in position, velocity, RPM and hub
pixels; slerp in attitude) and is NaN outside the span the log's ground truth covers, so
nothing is ever extrapolated into an error figure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from propsense.flightlog import FlightLog, HubsTruth, PoseTrajectory, RpmTruth, TargetTruth
from propsense.frames import quat_to_rotmat, roll_pitch_from_bz, slerp_quat


def interp_inside(t_query, t_s, values) -> np.ndarray:
    """``np.interp`` column by column, NaN outside ``[t_s[0], t_s[-1]]``.

    ``values`` is (N,) or (N, ...); the result has the query's length first. A NaN sample
    makes the interval on either side of it NaN (a hub that left the image stays unknown).
    """
    tq = np.atleast_1d(np.asarray(t_query, float))
    v = np.asarray(values, float)
    flat = v.reshape(len(t_s), -1)
    out = np.empty((len(tq), flat.shape[1]))
    for j in range(flat.shape[1]):
        out[:, j] = np.interp(tq, t_s, flat[:, j])
        # np.interp hides a NaN neighbour when the query hits a sample exactly; make it explicit.
        nan_rows = np.isnan(flat[:, j])
        if nan_rows.any():
            i = np.clip(np.searchsorted(t_s, tq), 1, len(t_s) - 1)
            out[nan_rows[i] | nan_rows[i - 1], j] = np.nan
    if len(t_s) == 0:
        out[:] = np.nan
    else:
        out[(tq < t_s[0] - 1e-9) | (tq > t_s[-1] + 1e-9)] = np.nan
    return out.reshape((len(tq),) + v.shape[1:])


def truth_roll_pitch_deg(q_world_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch [deg] of the truth attitude by the paper's yaw-free decomposition.

    b_z = third column of R_world_body, then φ = asin(−b_y), θ = atan2(b_x, b_z)
    (:func:`propsense.frames.roll_pitch_from_bz`), the same decomposition the estimators use.
    """
    R = quat_to_rotmat(q_world_body)
    roll, pitch = roll_pitch_from_bz(R[..., :, 2])
    return np.degrees(roll), np.degrees(pitch)


@dataclass
class TruthState:
    """The eight evaluated state components at the query times (NaN outside the truth)."""

    t_s: np.ndarray
    p: np.ndarray  # (N, 3) [m]
    v: np.ndarray  # (N, 3) [m/s]
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    bz: np.ndarray | None = None  # (N, 3) body z axis in world
    yaw_deg: np.ndarray | None = None  # heading of the body x axis about world z

    def as_matrix(self) -> np.ndarray:
        """(N, 8): px, py, pz, vx, vy, vz, roll_deg, pitch_deg (ESTIMATE_DTYPE order)."""
        return np.column_stack([self.p, self.v, self.roll_deg, self.pitch_deg])


class GroundTruth:
    """A flight log's ground truth, loaded once, queried at any times."""

    def __init__(self, log: FlightLog):
        log.require_ground_truth()
        self.log = log
        self.meta = log.meta
        self.target: TargetTruth = log.target_truth()
        self.rpm: RpmTruth = log.rpm_truth()
        self.hubs: HubsTruth | None = log.hubs_truth()
        self.observer: PoseTrajectory = log.observer()
        self.motor_ids = list(self.rpm.motor_ids)

    # ------------------------------------------------------------------ spans
    @property
    def t_start_s(self) -> float:
        return float(max(self.target.t_s[0], self.rpm.t_s[0]))

    @property
    def t_end_s(self) -> float:
        return float(min(self.target.t_s[-1], self.rpm.t_s[-1]))

    # ------------------------------------------------------------------ state
    def state_at(self, t_s) -> TruthState:
        t = np.atleast_1d(np.asarray(t_s, float))
        tt = self.target
        p = interp_inside(t, tt.t_s, tt.p)
        v = interp_inside(t, tt.t_s, tt.v)
        q = slerp_quat(t, tt.t_s, tt.q_xyzw)
        roll, pitch = truth_roll_pitch_deg(q)
        R = quat_to_rotmat(q)
        bz = R[:, :, 2].copy()
        yaw = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
        outside = ~np.isfinite(p[:, 0])
        for a in (roll, pitch, bz, yaw):
            a[outside] = np.nan
        return TruthState(t, p, v, roll, pitch, bz, yaw)

    def rpm_at(self, t_s, motor_index) -> np.ndarray:
        """Truth RPM of motor column ``motor_index[i]`` at ``t_s[i]`` (NaN outside the truth)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        all_motors = interp_inside(t, self.rpm.t_s, self.rpm.rpm)  # (N, M)
        idx = np.asarray(motor_index, int)
        out = np.full(len(t), np.nan)
        ok = idx >= 0
        out[ok] = all_motors[np.flatnonzero(ok), idx[ok]]
        return out

    # ------------------------------------------------------------------ image geometry
    def camera_pose_at(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """R_world_camera (N, 3, 3) and t_world_camera (N, 3), NaN outside the observer log."""
        t = np.atleast_1d(np.asarray(t_s, float))
        obs = self.observer
        R_wf = quat_to_rotmat(slerp_quat(t, obs.t_s, obs.q_xyzw))
        p_wf = interp_inside(t, obs.t_s, obs.p)
        T_fc = self.meta.T_fcu_camera
        R_wc = R_wf @ T_fc.R
        t_wc = p_wf + np.einsum("nij,j->ni", R_wf, T_fc.t)
        return R_wc, t_wc

    def hub_camera_points(self, t_s) -> np.ndarray:
        """(N, M, 3) motor hubs in the camera frame at ``t_s`` from the truth poses."""
        t = np.atleast_1d(np.asarray(t_s, float))
        tt = self.target
        p = interp_inside(t, tt.t_s, tt.p)
        R_wb = quat_to_rotmat(slerp_quat(t, tt.t_s, tt.q_xyzw))
        motors = {m.id: np.asarray(m.position_m, float) for m in self.meta.vehicle.motors}
        hub_body = np.stack([motors[i] for i in self.motor_ids])  # (M, 3)
        hub_world = p[:, None, :] + np.einsum("nij,mj->nmi", R_wb, hub_body)
        R_wc, t_wc = self.camera_pose_at(t)
        return np.einsum("nji,nmj->nmi", R_wc, hub_world - t_wc[:, None, :])

    def _project(self, pc: np.ndarray) -> np.ndarray:
        import cv2

        cam = self.meta.camera
        n, m, _ = pc.shape
        flat = pc.reshape(-1, 3)
        uv = np.full((flat.shape[0], 2), np.nan)
        front = np.isfinite(flat).all(axis=1) & (flat[:, 2] > 1e-6)
        if front.any():
            pts, _ = cv2.projectPoints(
                flat[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs
            )
            uv[front] = pts.reshape(-1, 2)
        return uv.reshape(n, m, 2)

    def hubs_px_at(self, t_s) -> np.ndarray:
        """(N, M, 2) hub pixels: ``gt_hubs_px.csv`` interpolated when the log has it, else
        the truth poses projected through the camera model. NaN when not in the image."""
        t = np.atleast_1d(np.asarray(t_s, float))
        if self.hubs is not None:
            order = [self.hubs.motor_ids.index(i) for i in self.motor_ids]
            uv = interp_inside(t, self.hubs.t_s, self.hubs.uv[:, order, :])
        else:
            uv = self._project(self.hub_camera_points(t))
        cam = self.meta.camera
        outside = (uv[..., 0] < 0) | (uv[..., 0] > cam.width - 1) | (uv[..., 1] < 0) | (uv[..., 1] > cam.height - 1)
        uv[outside] = np.nan
        return uv

    def propeller_radius_px_at(self, t_s) -> np.ndarray:
        """(N, M) apparent propeller radius [px]: f · r_prop / depth of each hub."""
        z = self.hub_camera_points(t_s)[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = self.meta.camera.focal_px * self.meta.vehicle.propeller_radius_m / z
        r[~(z > 0)] = np.nan
        return r

    def distance_at(self, t_s) -> np.ndarray:
        """|p_target − p_observer| [m] from the truth (observer FCU origin)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        p_t = interp_inside(t, self.target.t_s, self.target.p)
        p_o = interp_inside(t, self.observer.t_s, self.observer.p)
        return np.linalg.norm(p_t - p_o, axis=1)


def match_to_motors(uv_px: np.ndarray, hubs_px: np.ndarray, gate_px: np.ndarray) -> np.ndarray:
    """Index of the nearest visible hub for each tracked propeller, −1 when none is within the gate.

    ``uv_px`` (N, 2) tracked centres, ``hubs_px`` (N, M, 2) hubs at the same times (NaN = not
    visible), ``gate_px`` (N,) or (N, M) largest accepted distance.
    """
    if len(uv_px) == 0 or hubs_px.shape[1] == 0:
        return np.full(len(uv_px), -1, int)
    d = np.linalg.norm(hubs_px - np.asarray(uv_px, float)[:, None, :], axis=2)  # (N, M)
    d = np.where(np.isfinite(d), d, np.inf)
    best = np.argmin(d, axis=1)
    dist = d[np.arange(len(d)), best]
    gate = np.broadcast_to(np.asarray(gate_px, float).reshape(len(d), -1), d.shape)
    gate_best = gate[np.arange(len(d)), best]
    ok = np.isfinite(dist) & ~(dist > np.where(np.isfinite(gate_best), gate_best, np.inf))
    return np.where(ok, best, -1)


__all__ = ["GroundTruth", "TruthState", "interp_inside", "truth_roll_pitch_deg", "match_to_motors"]
