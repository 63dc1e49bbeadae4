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

import math
from dataclasses import dataclass
from itertools import permutations

import numba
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
        if detection.scores is not None or self.num_points != 1 or not self.detected_at_least_once_points[0]:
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


@numba.njit(cache=True, nogil=True)
def _kf_point_update(x, pv, pvc, vv, rr, z, q):
    """OptimizedKalmanFilter.update for H = I and the default R, coordinate by coordinate
    (Norfair's expressions in Norfair's order)."""
    for i in range(2):
        r = rr[i, 0]
        error = z[i, 0] - x[i, 0]
        vel_plus_cov = pvc[i, 0] + vv[i, 0]
        added = pv[i, 0] + pvc[i, 0] + vel_plus_cov + q + r
        r_over = r / added
        vel_over = vel_plus_cov / added
        x[i, 0] += (1.0 - r_over) * error
        x[2 + i, 0] += vel_over * error
        pv[i, 0] = (1.0 - r_over) * r
        pvc[i, 0] = vel_over * r
        vv[i, 0] += q - vel_over * vel_over * added


@numba.njit(cache=True, nogil=True)
def _greedy_match(c, o, thr):
    """Norfair's matching of candidates ``c`` (n, 2) to objects ``o`` (m, 2): the distance
    matrix as CentroidDistance gives it (float64 hypot stored as float32), then, while its
    minimum is below ``thr``, the first minimum (np.argmin) is matched and its row and column
    set to float32(thr + 1). Returns (matches (k, 3): candidate, object, distance in match
    order; column minima; any distance non-zero; any NaN)."""
    n_c, n_o = c.shape[0], o.shape[0]
    d = np.empty((n_c, n_o), dtype=np.float32)
    has_nan = False
    nonzero = False
    for i in range(n_c):
        for j in range(n_o):
            v = np.float32(np.hypot(c[i, 0] - o[j, 0], c[i, 1] - o[j, 1]))
            d[i, j] = v
            has_nan = has_nan or v != v
            nonzero = nonzero or v != 0
    mins = np.empty(n_o)
    for j in range(n_o):
        m = d[0, j]
        for i in range(1, n_c):
            m = min(m, d[i, j])
        mins[j] = m
    out = np.empty((min(n_c, n_o), 3))
    k = 0
    if has_nan:
        return out[:0], mins, nonzero, has_nan
    mask = np.float32(thr + 1.0)
    while True:
        best = np.float32(np.inf)
        bi, bj = -1, -1
        for i in range(n_c):
            for j in range(n_o):
                if d[i, j] < best:
                    best, bi, bj = d[i, j], i, j
        if bi < 0 or not best < thr:
            break
        out[k, 0], out[k, 1], out[k, 2] = bi, bj, best
        k += 1
        for j in range(n_o):
            d[bi, j] = mask
        for i in range(n_c):
            d[i, bj] = mask
    return out[:k], mins, nonzero, has_nan


class _LeanKalmanFilter(OptimizedKalmanFilter):
    """Norfair's OptimizedKalmanFilter with its update for a fully observed one-point detection
    (H = I, default R) done per coordinate in one compiled call, in the same operation order as
    :meth:`OptimizedKalmanFilter.update` (so the same results); anything else goes to it."""

    def update(self, detection_points_flatten, R=None, H=None):
        if R is not None or H is not None or self.dim_z != 2:
            return super().update(detection_points_flatten, R, H)
        _kf_point_update(self.x, self.pos_variance, self.pos_vel_covariance, self.vel_variance, self.default_r,
                         detection_points_flatten, float(self.q_Q))


    def predict(self):
        if self.dim_z != 2:
            return super().predict()
        x = self.x  # x[:2] += x[2:], element by element (the same two additions)
        x[0, 0] += x[2, 0]
        x[1, 0] += x[3, 0]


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


class _LeanTracker(Tracker):
    """Norfair's ``Tracker`` whose :meth:`update` does, for one-point detections without scores
    and no re-identification or camera motion, what :meth:`Tracker.update` does — drop the
    objects whose hit counter went negative, step every object (hit counters, age, Kalman
    predict), match the initialised objects to the detections greedily by the smallest float32
    centroid distance below the threshold, then the initialising ones to the rest, and start
    an object on every detection left — with the distances and the greedy loop in one compiled
    call instead of Norfair's numpy calls on 4 x 4 matrices. The objects, their
    filters and hits are Norfair's (the lean ones above); anything else goes to Norfair's
    own update. tests/frontend/test_tracking.py checks it against an unmodified Norfair tracker."""

    def _lean_ok(self, detections, coord_transformations) -> bool:
        return (coord_transformations is None and self.reid_distance_function is None
                and self.reid_hit_counter_max is None and isinstance(self.distance_function, CentroidDistance)
                # a threshold float32 holds exactly compares the same against float32 distances
                and float(np.float32(self.distance_threshold)) == float(self.distance_threshold)
                and all(d.scores is None and d.absolute_points.shape == (1, 2) for d in detections or ()))

    def update(self, detections=None, period: int = 1, coord_transformations=None):
        if not self._lean_ok(detections, coord_transformations):
            return super().update(detections, period, coord_transformations)
        objs = [o for o in self.tracked_objects if o.hit_counter >= 0]
        self.tracked_objects = objs
        for o in objs:  # TrackedObject.tracker_step (reid_hit_counter stays None without re-identification)
            if o.reid_hit_counter is None:
                if o.hit_counter <= 0:
                    o.reid_hit_counter = o.reid_hit_counter_max
            else:
                o.reid_hit_counter -= 1
            o.hit_counter -= 1
            o.point_hit_counter -= 1
            o.age += 1
            o.filter.predict()
        dets = list(detections) if detections else []
        dets = self._match_in_place([o for o in objs if not o.is_initializing], dets, period)
        dets = self._match_in_place([o for o in objs if o.is_initializing], dets, period)
        for detection in dets:
            self.tracked_objects.append(self._obj_factory.create(
                initial_detection=detection, hit_counter_max=self.hit_counter_max,
                initialization_delay=self.initialization_delay,
                pointwise_hit_counter_max=self.pointwise_hit_counter_max,
                detection_threshold=self.detection_threshold, period=period, filter_factory=self.filter_factory,
                past_detections_length=self.past_detections_length, reid_hit_counter_max=self.reid_hit_counter_max,
                coord_transformations=None))
        return [o for o in self.tracked_objects if not o.is_initializing and o.hit_counter >= 0]

    def _match_in_place(self, objects: list, candidates: list, period: int) -> list:
        """Tracker._update_objects_in_place for detections: hit the matched objects, return the
        unmatched candidates in their order."""
        if not candidates or not objects:
            return candidates
        o_xy = np.array([(o.filter.x[0, 0], o.filter.x[1, 0]) for o in objects])
        c_xy = np.array([d.absolute_points[0] for d in candidates])
        thr = float(self.distance_threshold)
        matches, mins, nonzero, has_nan = _greedy_match(c_xy, o_xy, thr)
        if has_nan:
            raise ValueError("\nReceived nan values from distance function, please check your distance function for errors!")
        if nonzero:  # Norfair's debugging attribute
            for o, m in zip(objects, mins.tolist()):
                o.current_min_distance = m if m < thr else None
        used = set()
        for i, j, dd in matches.tolist():
            i, j = int(i), int(j)
            objects[j].hit(candidates[i], period=period)
            objects[j].last_distance = dd
            used.add(i)
        return [c for i, c in enumerate(candidates) if i not in used]


def lean_norfair_tracker(**kwargs) -> Tracker:
    """A Norfair ``Tracker`` (Euclidean distance on centroids) with the cheap paths above (update,
    distance, hit, Kalman predict and update: the same arithmetic); matching, hit counters,
    initialisation delay and the constant-velocity Kalman filter's model are Norfair's own."""
    tracker = _LeanTracker(distance_function="euclidean", filter_factory=_LeanKalmanFilterFactory(), **kwargs)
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
            centre = np.asarray(self._centre_from(known), float)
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
    def _centre_from(self, pos: dict) -> tuple[float, float]:
        """Centre from the propellers' positions (u, v) (see the module docstring), in Python
        floats with numpy's summation order (left to right, then the division)."""
        if len(pos) == 4:
            (a, b), (c, d), (e, f), (g, h) = pos.values()
            return ((a + c + e + g) / 4, (b + d + f + h) / 4)
        for a, b in _DIAGONALS:
            if a in pos and b in pos:
                return (0.5 * (pos[a][0] + pos[b][0]), 0.5 * (pos[a][1] + pos[b][1]))
        est = [(pos[p][0] - self._offset[p][0], pos[p][1] - self._offset[p][1]) for p in pos if p in self._offset]
        if est:
            su, sv = est[0]
            for u, v in est[1:]:
                su += u
                sv += v
            return (su / len(est), sv / len(est))
        return (np.nan, np.nan)

    # ------------------------------------------------------------------ update
    def update(self, detections: np.ndarray, t_s: float) -> TrackedProps:
        """Feed one chunk's detections (DETECTION_DTYPE, prop_id ignored)."""
        self._frame += 1
        frame = self._frame
        us, vs = detections["u_px"].tolist(), detections["v_px"].tolist()
        dets = [_detection(np.array([[u, v]]), (frame, i, n))
                for i, (u, v, n) in enumerate(zip(us, vs, detections["n_events"].tolist()))]
        active = self.tracker.update(detections=dets)
        alive_ids = {o.global_id for o in self.tracker.tracked_objects}
        self._id_of_track = {g: p for g, p in self._id_of_track.items() if g in alive_ids}

        by_id = {self._id_of_track[o.global_id]: o for o in active if o.global_id in self._id_of_track}
        new = [o for o in active if o.global_id not in self._id_of_track and o.last_detection.data[0] == frame]
        if new:
            self._assign_ids(new, {pid: _position(o) for pid, o in by_id.items()})
            by_id = {self._id_of_track[o.global_id]: o for o in active if o.global_id in self._id_of_track}
        positions = {pid: _position(o) for pid, o in by_id.items()}

        centre = self._centre_from(positions) if positions else (np.nan, np.nan)
        if math.isfinite(centre[0]) and math.isfinite(centre[1]) and (len(positions) >= 3 or any(
                a in positions and b in positions for a, b in _DIAGONALS)):
            for pid, (u, v) in positions.items():
                self._offset[pid] = (u - centre[0], v - centre[1])
        self.centre_px = np.array(centre)

        pids = sorted(by_id)
        detected = [by_id[pid].last_detection.data[0] == frame for pid in pids]
        if all(detected):
            rows = detections[[by_id[pid].last_detection.data[1] for pid in pids]]
        else:
            rows = np.zeros(len(pids), dtype=DETECTION_DTYPE)
            for k, pid in enumerate(pids):
                o = by_id[pid]
                if detected[k]:
                    rows[k] = detections[o.last_detection.data[1]]
                    continue
                row = self._last_row[pid].copy() if pid in self._last_row else np.zeros((), dtype=DETECTION_DTYPE)
                # Predicted: move the last box with the track, no events this chunk.
                eu, ev = positions[pid]
                du = eu - float(row["u_px"])
                dv = ev - float(row["v_px"])
                for f, d in (("bbox_x0", du), ("bbox_x1", du), ("bbox_y0", dv), ("bbox_y1", dv)):
                    row[f] = int(round(float(row[f]) + d))
                row["n_events"] = 0
                row["u_px"], row["v_px"] = eu, ev
                rows[k] = row
        rows["t_s"] = t_s
        rows["prop_id"] = pids
        rows["valid"] = detected
        if any(detected):
            last = rows.copy()  # private: the caller may keep or change ``rows``
            for k, pid in enumerate(pids):
                if detected[k]:
                    self._last_row[pid] = last[k]
        return TrackedProps(rows=rows, centre_px=self.centre_px.copy())


def _position(obj) -> tuple[float, float]:
    """A Norfair object's position estimate (its ``estimate[0]``) as Python floats."""
    x = obj.filter.x
    return (float(x[0, 0]), float(x[1, 0]))


def _detection(points: np.ndarray, data) -> Detection:
    """``Detection(points, data=data)`` for a (1, 2) float array, without Norfair's argument
    checks (the same attributes)."""
    d = Detection.__new__(Detection)
    d.points = points
    d.scores = None
    d.data = data
    d.label = None
    d.absolute_points = points.copy()
    d.embedding = None
    d.age = None
    return d
