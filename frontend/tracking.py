"""Propeller tracking with stable IDs 1–4 and the quadrotor-centre track (paper Sec. III-C).

Norfair associates detections across chunks by the Euclidean distance of their centroids
(c_x, c_y); a track that misses detections is predicted by Norfair's constant-velocity Kalman
filter for up to ``hit_counter_max`` chunks before it is dropped.

Norfair's own track numbers grow without bound; the paper's propeller IDs are 1–4 by quadrant
around the quadrotor centre, numbered from the top-right quadrant anticlockwise as seen in
the image (v grows downwards): 1 top-right, 2 top-left, 3 bottom-left, 4 bottom-right. An ID
is given once, when a track is established, to the free ID whose expected position (its last
offset from the centre, or its canonical quadrant when never seen) is nearest in bearing; it
then stays with the track, so a propeller that crosses a quadrant boundary (the target yaws)
keeps its ID.

Centre of the quadrotor: the mean of the four propeller positions; with three, the midpoint
of the diagonal pair (1–3 or 2–4) present; with fewer, each visible propeller minus its last
known offset from the centre, averaged.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np
from norfair import Detection, Tracker
from norfair.distances import Distance
from norfair.filter import OptimizedKalmanFilter, OptimizedKalmanFilterFactory
from norfair.tracker import TrackedObject, _TrackedObjectFactory

from propsense.records import DETECTION_DTYPE

PROP_IDS = (1, 2, 3, 4)
# Canonical bearing of each ID's quadrant in image coordinates (u right, v down).
_CANONICAL_DIR = {1: (1.0, -1.0), 2: (-1.0, -1.0), 3: (-1.0, 1.0), 4: (1.0, 1.0)}
_DIAGONALS = ((1, 3), (2, 4))


def quadrant_id(du: float, dv: float) -> int:
    """Paper's quadrant number of an offset (du, dv) from the centre (image coordinates)."""
    if dv <= 0:
        return 1 if du >= 0 else 2
    return 4 if du >= 0 else 3


def _bearing_gap(a: np.ndarray, b: np.ndarray) -> float:
    d = np.arctan2(a[1], a[0]) - np.arctan2(b[1], b[0])
    return float(abs((d + np.pi) % (2 * np.pi) - np.pi))


class CentroidDistance(Distance):
    """Norfair's ``"euclidean"`` distance between one-point detections and track estimates, as
    one small numpy expression (Norfair's generic vectorised path groups by label and stacks
    per object; with four centroids its bookkeeping cost more than the distances)."""

    def get_distances(self, objects, candidates) -> np.ndarray:
        out = np.full((len(candidates), len(objects)), np.inf, dtype=np.float32)
        if not objects or not candidates:
            return out
        o = np.array([ob.filter.x[:2, 0] for ob in objects])
        c = np.array([cd.points[0] if isinstance(cd, Detection) else cd.filter.x[:2, 0] for cd in candidates])
        out[:] = np.hypot(c[:, None, 0] - o[None, :, 0], c[:, None, 1] - o[None, :, 1])
        return out


class _LeanTrackedObject(TrackedObject):
    """Norfair's TrackedObject with the hit of a one-point, score-less detection in a few scalar
    operations instead of ~30 numpy calls. Same arithmetic as :meth:`TrackedObject.hit` for that case (its
    sensor masks are then all ones: H = I, every point detected since the first hit); any
    other detection goes through Norfair's own method. tests/frontend/test_tracking.py checks
    the estimates against an unmodified Norfair tracker."""

    def hit(self, detection: Detection, period: int = 1):
        if detection.scores is not None or self.num_points != 1 or not self.detected_at_least_once_points.all():
            return super().hit(detection, period)
        self._conditionally_add_to_past_detections(detection)
        self.last_detection = detection
        self.hit_counter = min(self.hit_counter + 2 * period, self.hit_counter_max)
        if self.is_initializing and self.hit_counter > self.initialization_delay:
            self.is_initializing = False
            self._acquire_ids()
        count = int(self.point_hit_counter[0]) + 2 * period
        self.point_hit_counter[0] = min(max(count, 0), self.pointwise_hit_counter_max)
        self.filter.update(detection.absolute_points.reshape(-1, 1))


class _LeanKalmanFilter(OptimizedKalmanFilter):
    """Norfair's OptimizedKalmanFilter with its update for a fully observed one-point detection
    (H = I, default R) done per coordinate on Python floats, in the same operation order as
    :meth:`OptimizedKalmanFilter.update` (so the same results); anything else goes to it."""

    def update(self, detection_points_flatten, R=None, H=None):
        if R is not None or H is not None or self.dim_z != 2:
            return super().update(detection_points_flatten, R, H)
        x, pv, pvc, vv, rr = self.x, self.pos_variance, self.pos_vel_covariance, self.vel_variance, self.default_r
        q = self.q_Q
        for i in (0, 1):
            r = float(rr[i, 0])
            error = float(detection_points_flatten[i, 0]) - float(x[i, 0])
            vel_plus_cov = float(pvc[i, 0]) + float(vv[i, 0])
            added = float(pv[i, 0]) + float(pvc[i, 0]) + vel_plus_cov + q + r
            r_over = r / added
            vel_over = vel_plus_cov / added
            x[i, 0] += (1 - r_over) * error
            x[2 + i, 0] += vel_over * error
            pv[i, 0] = (1 - r_over) * r
            pvc[i, 0] = vel_over * r
            vv[i, 0] += q - vel_over * vel_over * added


class _LeanKalmanFilterFactory(OptimizedKalmanFilterFactory):
    def create_filter(self, initial_detection: np.ndarray):
        dim_z = initial_detection.shape[0] * initial_detection.shape[1]
        f = _LeanKalmanFilter(2 * dim_z, dim_z, pos_variance=self.pos_variance,
                              pos_vel_covariance=self.pos_vel_covariance, vel_variance=self.vel_variance,
                              q=self.Q, r=self.R)
        f.x[:dim_z] = np.expand_dims(initial_detection.flatten(), 0).T
        return f


class _LeanObjectFactory(_TrackedObjectFactory):
    def create(self, initial_detection, hit_counter_max, initialization_delay, pointwise_hit_counter_max,
               detection_threshold, period, filter_factory, past_detections_length, reid_hit_counter_max,
               coord_transformations):
        return _LeanTrackedObject(
            obj_factory=self, initial_detection=initial_detection, hit_counter_max=hit_counter_max,
            initialization_delay=initialization_delay, pointwise_hit_counter_max=pointwise_hit_counter_max,
            detection_threshold=detection_threshold, period=period, filter_factory=filter_factory,
            past_detections_length=past_detections_length, reid_hit_counter_max=reid_hit_counter_max,
            coord_transformations=coord_transformations)


def lean_norfair_tracker(**kwargs) -> Tracker:
    """A Norfair ``Tracker`` (Euclidean distance on centroids) with the cheap paths above (distance,
    hit, Kalman update: the same arithmetic); matching, hit counters, initialisation delay and
    the constant-velocity Kalman filter's model are Norfair's own."""
    tracker = Tracker(distance_function="euclidean", filter_factory=_LeanKalmanFilterFactory(), **kwargs)
    tracker.distance_function = CentroidDistance()
    tracker._obj_factory = _LeanObjectFactory()
    return tracker


@dataclass
class TrackedProps:
    """Output of one tracker update: one DETECTION_DTYPE row per tracked ID (valid False when
    predicted only) and the quadrotor centre [px] (NaN when unknown)."""

    rows: np.ndarray
    centre_px: np.ndarray


class PropellerTracker:
    def __init__(self, distance_threshold_px: float = 60.0, hit_counter_max: int = 10, id_min_hits: int = 2):
        self.hit_counter_max = int(hit_counter_max)
        self.tracker = lean_norfair_tracker(
            distance_threshold=float(distance_threshold_px),
            past_detections_length=0,  # only last_detection is read
            hit_counter_max=self.hit_counter_max,
            initialization_delay=min(max(int(id_min_hits) - 1, 0), self.hit_counter_max - 1),
        )
        self._id_of_track: dict[int, int] = {}  # Norfair global_id -> prop ID
        self._offset: dict[int, np.ndarray] = {}  # prop ID -> last offset from the centre [px]
        self._last_row: dict[int, np.ndarray] = {}  # prop ID -> last detected row (for size, bbox)
        self._frame = 0
        self.centre_px = np.array([np.nan, np.nan])

    # ------------------------------------------------------------------ ID assignment
    def _expected_dir(self, pid: int, radius: float) -> np.ndarray:
        if pid in self._offset:
            return self._offset[pid]
        return np.asarray(_CANONICAL_DIR[pid]) * radius

    def _assign_ids(self, candidates: list, positions: dict[int, np.ndarray]) -> None:
        free = [p for p in PROP_IDS if p not in self._id_of_track.values()]
        if not free or not candidates:
            return
        known = {pid: positions[pid] for pid in positions}
        cand_pos = np.array([np.asarray(o.estimate[0], float) for o in candidates])
        if known:
            centre = self._centre_from(known)
            if not np.all(np.isfinite(centre)):
                centre = np.mean(np.concatenate([np.array(list(known.values())), cand_pos]), axis=0)
        else:
            centre = cand_pos.mean(axis=0)
        radius = np.mean([np.linalg.norm(v) for v in self._offset.values()]) if self._offset else None
        if radius is None or not np.isfinite(radius) or radius <= 0:
            spread = np.linalg.norm(cand_pos - centre, axis=1)
            radius = float(np.mean(spread)) if len(spread) and np.mean(spread) > 0 else 1.0
        # A track far beyond the propeller ring around a known centre is not a propeller.
        if known:
            ok = [np.linalg.norm(p - centre) <= 2.5 * radius for p in cand_pos]
            candidates = [c for c, k in zip(candidates, ok) if k]
            cand_pos = cand_pos[np.array(ok, dtype=bool)] if len(ok) else cand_pos
        if not candidates:
            return
        if len(candidates) > len(free):  # prefer the most event-rich candidates
            order = np.argsort([-o.last_detection.data[2] for o in candidates])[: len(free)]
            candidates = [candidates[i] for i in order]
            cand_pos = cand_pos[order]
        best, best_cost = None, np.inf
        for perm in permutations(free, len(candidates)):
            cost = sum(
                _bearing_gap(cand_pos[i] - centre, self._expected_dir(pid, radius)) for i, pid in enumerate(perm)
            )
            if cost < best_cost:
                best, best_cost = perm, cost
        for obj, pid in zip(candidates, best):
            self._id_of_track[obj.global_id] = pid

    # ------------------------------------------------------------------ centre
    def _centre_from(self, pos: dict[int, np.ndarray]) -> np.ndarray:
        if len(pos) == 4:
            return np.mean(np.array(list(pos.values())), axis=0)
        for a, b in _DIAGONALS:
            if a in pos and b in pos:
                return 0.5 * (pos[a] + pos[b])
        est = [pos[p] - self._offset[p] for p in pos if p in self._offset]
        if est:
            return np.mean(np.array(est), axis=0)
        return np.array([np.nan, np.nan])

    # ------------------------------------------------------------------ update
    def update(self, detections: np.ndarray, t_s: float) -> TrackedProps:
        """Feed one chunk's detections (DETECTION_DTYPE, prop_id ignored)."""
        self._frame += 1
        frame = self._frame
        uv = np.stack([detections["u_px"], detections["v_px"]], axis=1).astype(float)
        dets = [Detection(points=uv[i : i + 1], data=(frame, i, n))
                for i, n in enumerate(detections["n_events"].tolist())]
        active = self.tracker.update(detections=dets)
        alive_ids = {o.global_id for o in self.tracker.tracked_objects}
        self._id_of_track = {g: p for g, p in self._id_of_track.items() if g in alive_ids}

        by_id = {self._id_of_track[o.global_id]: o for o in active if o.global_id in self._id_of_track}
        positions = {pid: np.asarray(o.estimate[0], float) for pid, o in by_id.items()}
        new = [o for o in active if o.global_id not in self._id_of_track and o.last_detection.data[0] == frame]
        if new:
            self._assign_ids(new, positions)
            by_id = {self._id_of_track[o.global_id]: o for o in active if o.global_id in self._id_of_track}
            positions = {pid: np.asarray(o.estimate[0], float) for pid, o in by_id.items()}

        centre = self._centre_from(positions) if positions else np.array([np.nan, np.nan])
        if np.all(np.isfinite(centre)) and (len(positions) >= 3 or any(
                a in positions and b in positions for a, b in _DIAGONALS)):
            for pid, p in positions.items():
                self._offset[pid] = p - centre
        self.centre_px = centre

        pids = sorted(by_id)
        rows = np.zeros(len(pids), dtype=DETECTION_DTYPE)
        detected = np.array([by_id[pid].last_detection.data[0] == frame for pid in pids], dtype=bool)
        for k, pid in enumerate(pids):
            o = by_id[pid]
            if detected[k]:
                rows[k] = detections[o.last_detection.data[1]]
                self._last_row[pid] = rows[k].copy()
            else:
                row = self._last_row.get(pid, np.zeros((), dtype=DETECTION_DTYPE)).copy()
                # Predicted: move the last box with the track, no events this chunk.
                du = float(o.estimate[0][0]) - float(row["u_px"])
                dv = float(o.estimate[0][1]) - float(row["v_px"])
                for f, d in (("bbox_x0", du), ("bbox_x1", du), ("bbox_y0", dv), ("bbox_y1", dv)):
                    row[f] = int(round(float(row[f]) + d))
                row["n_events"] = 0
                row["u_px"], row["v_px"] = o.estimate[0]
                rows[k] = row
        rows["t_s"] = t_s
        rows["prop_id"] = pids
        rows["valid"] = detected
        return TrackedProps(rows=rows, centre_px=centre)
