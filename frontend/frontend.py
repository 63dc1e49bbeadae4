"""The streaming events -> per-propeller RPM frontend (paper Sec. III-B to III-D).

``Frontend.process(chunk)`` runs, on one chunk and with every stage's state carried to the next:
noise filter → event frame → detector (CC or HDBSCAN) → Norfair tracker with quadrant IDs →
per-propeller ROI binning, FFT and RPM Kalman filter. It never reads ground truth.

The events are read once for the first three: which detection a chunk gets (CC on the frame,
or re-detection in the tracked propellers' windows) depends only on the previous chunk's
tracks, so the noise filter's compiled pass also counts each kept event in its frame cell or
in its pixel of the re-detection windows' box, summed per window right after
(:meth:`frontend.noise_filter.NoiseFilter.filter`). The stage timings
(``timings_s`` wall, ``cpu_timings_s`` CPU of the calling thread) then mean: ``filter`` that
pass, ``frames`` preparing it (zeroing the frame, painting the windows), ``detect`` the
morphology and labelling (CC) or the rows from the window sums, ``track`` Norfair and the IDs,
``rpm`` the ROI binning (a second, lighter pass over the kept events), spectra and filters.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from propsense.config import CameraConfig, VehicleConfig
from propsense.events import EVENT_DTYPE, EventChunk
from propsense.records import DETECTION_DTYPE, RPM_DTYPE

from .config import FrontendConfig
from .detection import ConnectedComponentsDetector, HdbscanDetector, redetect_windows, rows_from_windows
from .event_frame import _luts, frame_shape
from .noise_filter import NoiseFilter
from .rpm import RpmBank, roi_boxes
from .tracking import PROP_IDS, PropellerTracker

log = logging.getLogger("propsense.frontend")

STAGES = ("filter", "frames", "detect", "track", "rpm")
FLOOD_EVENTS_PER_CHUNK = 2_000_000  # a warning, not a limit: above this a chunk is most likely a flicker


def radius_over_spacing(vehicle: VehicleConfig) -> float:
    """Propeller radius over the distance between neighbouring hubs (a body constant, no unit)."""
    p = np.array([m.position_m[:2] for m in vehicle.motors], float)
    d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    d[np.arange(len(p)), np.arange(len(p))] = np.inf
    return float(vehicle.propeller_radius_m / np.min(d))


TUNED_CELL_PX = 2  # [px] the frame cell the detector's fractions were tuned with (at 1280x720)


@dataclass(frozen=True)
class PixelScale:
    """The CC detector's and the re-detection's pixel thresholds (see :func:`pixel_scale`).

    ``far_radius_px`` r_far: apparent radius of a propeller at ``max_range_m``; ``cell_px`` the
    frame cell; ``min_area_px`` the eroded-blob area gate; ``redetect_min_major_px`` and
    ``redetect_min_events`` the re-detection gates; ``min_disk_radius_px`` the least disk radius
    the morphology is sized for (r_far).
    """

    far_radius_px: float
    cell_px: int
    min_area_px: float
    redetect_min_major_px: float
    redetect_min_events: int

    @property
    def min_disk_radius_px(self) -> float:
        return self.far_radius_px


def pixel_scale(focal_px: float, propeller_radius_m: float, cfg: FrontendConfig) -> PixelScale:
    """Pixel thresholds from the farthest target the detector looks for (``cfg.max_range_m``).

    A propeller of radius R at depth Z appears with radius r = f R / Z (pinhole), so the
    smallest disk in range is r_far = f R / Z_max. From it:

    * cell c (unless ``frame_cell_px`` fixes it): the largest whole number of px, at most the
      tuned 2, with r_far / c >= ``frame_cells_per_far_radius``. The morphology works in whole
      cells (erosion at least 1 cell, radii round(fraction · r / c)); with 2 px cells a 640x360
      disk at 9 m (r = 7.3 px) is 3.6 cells across its radius, so the 1-cell erosion floor took
      0.27 r and the closing (round(0.15 · 3.6) = 1 cell) bridged the 1.7 cm between disk and
      centre plate; 5 cells per radius keeps the 1-cell floor within ``cc_erosion_fraction`` r;
    * area gate: ``cc_min_area_fill`` · π (r_far − ``cc_erosion_cells`` · c)², the eroded area
      of the disk at Z_max, times the fraction of it a disk with holes still fills;
    * re-detection: at least ``redetect_min_major_fraction`` · r_far semi-major axis and
      ``redetect_min_event_density`` · π r_far² events (a disk's events scale with its area).

    At 1280x720 (f = 1030 px, r_far = 10.9 px at 12 m) these are the fixed values tuned
    before: 2 px cells, 149 px² (150), 6.0 px, 200 events.
    """
    r_far = float(focal_px) * float(propeller_radius_m) / float(cfg.max_range_m)
    cell = int(cfg.frame_cell_px)
    if cell <= 0:
        cell = max(1, min(TUNED_CELL_PX, int(math.floor(r_far / cfg.frame_cells_per_far_radius))))
    eroded = max(r_far - cfg.cc_erosion_cells * cell, 0.0)
    return PixelScale(
        far_radius_px=r_far, cell_px=cell, min_area_px=cfg.cc_min_area_fill * math.pi * eroded**2,
        redetect_min_major_px=cfg.redetect_min_major_fraction * r_far,
        redetect_min_events=int(round(cfg.redetect_min_event_density * math.pi * r_far**2)))


def apparent_disk_radius_px(detected: np.ndarray, tracked: np.ndarray, radius_over_spacing: float) -> float:
    """Apparent propeller radius [px] the CC morphology is sized by.

    The blobs' own size, the median semi-minor axis of the ``detected`` rows (one disk: b ≈ r;
    two disks merged into one blob: still b ≈ r, where a doubles), capped by the size the hub
    spacing implies: radius and spacing shrink alike with depth (r = f R / Z, s = f d / Z), so
    r ≤ (R / d) · s, with s the median distance of each ``tracked`` centre (detected or
    predicted) to its nearest neighbour (no cap with fewer than two). The cap stops a runaway
    seen at range on 640x360: four disks merged into one round blob gave b ≈ 3 r, a closing
    sized by it merged them again on the next chunk (CC recall 0.42 at 5-6 m on validation; the
    blobs' semi-major axes were used then, which two touching disks double as well). Merged disks give a centre between their hubs, a shorter spacing, a smaller
    closing, and the disks part again. A viewing tilt shortens s by at most its cosine, which
    errs the safe way (less closing).
    """
    # At most a handful of rows: Python floats, not numpy calls on tiny arrays.
    return min(_median(detected["semi_minor_px"].tolist()), spacing_radius_cap_px(tracked, radius_over_spacing))


def spacing_radius_cap_px(tracked: np.ndarray, radius_over_spacing: float) -> float:
    """The largest apparent radius [px] one disk can have next to the ``tracked`` centres:
    (R / d) · s, with s the median distance of each finite centre to its nearest neighbour
    (see :func:`apparent_disk_radius_px`); inf with fewer than two centres."""
    uv = [(u, v) for u, v in zip(tracked["u_px"].tolist(), tracked["v_px"].tolist())
          if math.isfinite(u) and math.isfinite(v)]
    if len(uv) < 2:
        return math.inf
    nearest = []
    for i, (u, v) in enumerate(uv):
        d = [math.hypot(u - u2, v - v2) for j, (u2, v2) in enumerate(uv) if j != i]
        nearest.append(min(d))
    return radius_over_spacing * _median(nearest)


def _median(values: list) -> float:
    """statistics.median of a non-empty list of floats (the same arithmetic, less overhead)."""
    data = sorted(values)
    n = len(data)
    if n % 2:
        return data[n // 2]
    return (data[n // 2 - 1] + data[n // 2]) / 2


@numba.njit(cache=True, nogil=True)
def _record_positions(prop_id, t_s, u_px, v_px, hist, hist_n):
    """Append (t, u, v) of each row to its propeller's ring in ``hist`` (the oldest overwritten)."""
    n_hist = hist.shape[1]
    for i in range(prop_id.shape[0]):
        p = np.int64(prop_id[i]) - 1
        j = hist_n[p] % n_hist
        hist[p, j, 0] = t_s[i]
        hist[p, j, 1] = u_px[i]
        hist[p, j, 2] = v_px[i]
        hist_n[p] += 1


@numba.njit(cache=True, nogil=True)
def _positions_at(hist, hist_n, pids, t_s):
    """(u, v) of each propeller ID in ``pids`` at its recorded row nearest in time to ``t_s``
    (the first of equally near ones, oldest first; NaN when none was recorded)."""
    n_hist = hist.shape[1]
    out = np.full((pids.shape[0], 2), np.nan)
    for i in range(pids.shape[0]):
        p = pids[i] - 1
        n = min(hist_n[p], n_hist)
        best_d = np.inf
        for m in range(n):
            j = (hist_n[p] - n + m) % n_hist
            d = abs(hist[p, j, 0] - t_s)
            if d < best_d:
                best_d = d
                out[i, 0] = hist[p, j, 1]
                out[i, 1] = hist[p, j, 2]
    return out


@dataclass
class ChunkResult:
    """What one chunk produced.

    ``t_s`` the chunk's centre [s]; ``events`` its STC-filtered events (EVENT_DTYPE);
    ``detections`` DETECTION_DTYPE rows of the tracked propellers 1..4 (``valid`` False when
    only predicted); ``rpm`` the RPM_DTYPE rows emitted (stamped at their window's centre);
    ``centre_px`` the quadrotor centre (u, v) [px], NaN when unknown.
    """

    t_s: float
    events: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=EVENT_DTYPE))
    detections: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=DETECTION_DTYPE))
    rpm: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=RPM_DTYPE))
    centre_px: np.ndarray = field(default_factory=lambda: np.array([np.nan, np.nan]))


class Frontend:
    """Streaming frontend for one camera and one target vehicle (see the module docstring)."""

    def __init__(self, camera: CameraConfig, vehicle: VehicleConfig, config: FrontendConfig | None = None):
        self.camera, self.vehicle = camera, vehicle
        self._radius_over_spacing = radius_over_spacing(vehicle)
        self.config = cfg = config or FrontendConfig()
        cfg.validate()
        self.filter = NoiseFilter(camera.width, camera.height, cfg.filter_mode, cfg.filter_window_us,
                                  cfg.filter_min_support)
        self.scale = scale = pixel_scale(camera.focal_px, vehicle.propeller_radius_m, cfg)
        self._frame = np.zeros(frame_shape(camera.width, camera.height, scale.cell_px), dtype=np.uint16)
        if cfg.detector == "cc":
            self.detector = ConnectedComponentsDetector(scale.cell_px, cfg.cc_min_events_per_cell,
                                                        cfg.cc_erosion_cells, scale.min_area_px, cfg.cc_max_area_px,
                                                        cfg.cc_density_radius_cells, cfg.cc_erosion_fraction,
                                                        cfg.cc_closing_fraction, cfg.cc_kernel,
                                                        min_disk_radius_px=scale.min_disk_radius_px)
        else:
            self.detector = HdbscanDetector(cfg.hdbscan_max_points, cfg.hdbscan_min_cluster_size,
                                            cfg.hdbscan_min_samples, cfg.hdbscan_min_major_px, cfg.hdbscan_min_events)
        self.tracker = PropellerTracker(cfg.track_distance_threshold_px, cfg.track_hit_counter_max,
                                        cfg.track_id_min_hits)
        self.rpm_bank = RpmBank(
            vehicle.blades, cfg.rpm_bin_us, cfg.rpm_window_ms, cfg.rpm_method, cfg.rpm_zero_pad, cfg.rpm_min,
            cfg.rpm_max, cfg.rpm_min_window_events, cfg.rpm_min_peak_ratio, cfg.rpm_kf_process_rpm_per_sqrt_s,
            cfg.rpm_kf_measurement_sigma_rpm, cfg.rpm_kf_gate_sigma, cfg.rpm_kf_reset_after, roi=cfg.rpm_roi,
            peak_sigma_scale=cfg.rpm_peak_sigma_scale,
        )
        n_hist = int(np.ceil(self.rpm_bank.window_s / 0.005)) + 4  # chunks of >= 5 ms back to the window centre
        # (t, u, v) of each propeller's last n_hist tracked rows, a ring per propeller; _hist_n
        # counts the rows ever written.
        self._hist = np.zeros((len(PROP_IDS), n_hist, 3))
        self._hist_n = np.zeros(len(PROP_IDS), dtype=np.int64)
        self.timings_s = {s: 0.0 for s in STAGES}  # wall-clock seconds per stage
        self.cpu_timings_s = {s: 0.0 for s in STAGES}  # CPU seconds of this thread per stage
        self.n_chunks = 0
        self.n_events_in = 0
        self.n_events_kept = 0
        self.n_rpm_rows = 0
        self.n_rpm_valid = 0
        self._warned: set[str] = set()
        self._last_t_end_us: int | None = None
        self._t_first_us: int | None = None
        self._last_rows = None
        self._window_axis_cap_px = math.inf
        self._ever_tracked = set()

    # ------------------------------------------------------------------ helpers
    def warn_once(self, key: str, message: str) -> None:
        """Log ``message`` the first time ``key`` occurs (bad input is reported once, not per chunk)."""
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)

    @property
    def warnings(self) -> set[str]:
        return set(self._warned)

    @property
    def latency_s(self) -> float:
        """Delay between an RPM estimate's instant (window centre) and its availability (window end)."""
        return self.rpm_bank.latency_s

    def _crop_cells(self):
        """Cell window around the four propellers tracked in the previous chunk, or None (whole frame)."""
        cfg = self.config
        rows = self._last_rows
        if cfg.cc_full_frame_every <= 0 or rows is None or int(rows["valid"].sum()) < 4 \
                or self.n_chunks % cfg.cc_full_frame_every == 0:
            return None
        r = float(np.median(rows["semi_major_px"]))
        m = max(20.0, r)
        c = self.scale.cell_px
        x0, x1 = float(rows["bbox_x0"].min()) - m, float(rows["bbox_x1"].max()) + m
        y0, y1 = float(rows["bbox_y0"].min()) - m, float(rows["bbox_y1"].max()) + m
        return (int(y0 // c), int(y1 // c) + 1, int(x0 // c), int(x1 // c) + 1)

    def _full_detection_due(self, every: int) -> bool:
        """The detector on the whole chunk: every ``every``-th chunk (``hdbscan_full_every`` or
        ``cc_redetect_every``; 0 or 1: always), and whenever the previous chunk did not track all
        four propellers (a lost or new one must be found); otherwise the tracked propellers are
        re-detected in windows around them (:func:`frontend.detection.redetect_in_windows`)."""
        rows = self._last_rows
        return every <= 1 or rows is None or int(rows["valid"].sum()) < 4 or self.n_chunks % every == 1

    # ------------------------------------------------------------------ processing
    def process(self, chunk: EventChunk) -> ChunkResult:
        cfg = self.config
        t_mid = chunk.t_mid_s
        ev = chunk.events
        n = len(ev)
        self.n_chunks += 1
        self.n_events_in += n
        if self._last_t_end_us is not None and chunk.t_start_us < self._last_t_end_us:
            self.warn_once("overlap", f"chunk starting at {chunk.t_start_us} µs overlaps the previous one; "
                                      "the RPM windows assume back-to-back chunks")
        self._last_t_end_us = chunk.t_end_us
        if n == 0:
            self.warn_once("empty", f"empty chunk at t = {t_mid:.3f} s (no events); tracks are predicted")
        elif n > FLOOD_EVENTS_PER_CHUNK:
            self.warn_once("flood", f"chunk at t = {t_mid:.3f} s holds {n} events (flicker or flood?)")

        t0, c0 = time.perf_counter(), time.thread_time()
        # Which detection this chunk gets is known before its events are read (it depends on the
        # previous chunk's tracks), so the noise filter fills the frame or the re-detection
        # windows from the kept events.
        full_cc = cfg.detector == "cc" and self._full_detection_due(cfg.cc_redetect_every)
        full_hdbscan = cfg.detector == "hdbscan" and self._full_detection_due(cfg.hdbscan_full_every)
        frame = windows = None
        if full_cc:
            self._frame.fill(0)
            frame = (self._frame,) + _luts(self.camera.width, self.camera.height, self.scale.cell_px)
        elif not full_hdbscan:
            windows = redetect_windows(self._last_rows, sensor=(self.camera.width, self.camera.height),
                                       max_axis_px=self._window_axis_cap_px)
        t1, c1 = time.perf_counter(), time.thread_time()
        events, _ = self.filter.filter(ev, frame, windows, want_mask=False)
        self.n_events_kept += len(events)
        if self.filter.n_out_of_sensor:
            self.warn_once("outside", f"events outside the {self.camera.width}x{self.camera.height} sensor dropped")
        t2, c2 = time.perf_counter(), time.thread_time()
        if full_cc:
            crop = self._crop_cells()
            dets = self.detector.detect(self._frame, events, t_mid, crop) if crop is not None else \
                self.detector.detect(self._frame, events, t_mid)
        elif full_hdbscan:
            dets = self.detector.detect(None, events, t_mid)
        else:
            dets = rows_from_windows(windows, t_mid, min_events=self.scale.redetect_min_events,
                                     min_major_px=self.scale.redetect_min_major_px)
        if len(dets) > cfg.max_detections:
            dets = dets[np.argsort(-dets["n_events"], kind="stable")[: cfg.max_detections]]
        t3, c3 = time.perf_counter(), time.thread_time()
        tracked = self.tracker.update(dets, t_mid)
        self._last_rows = tracked.rows
        good = tracked.rows[tracked.rows["valid"]]
        cap = spacing_radius_cap_px(tracked.rows, self._radius_over_spacing)
        # A re-detection window sized by more than one disk's radius reaches into the next disk
        # (at 640x360 and 9 m the 1.25 a + 4 px window of a 7.3 px disk ends 0.2 px short of it).
        self._window_axis_cap_px = max(cap, self.scale.far_radius_px)
        if len(good) and hasattr(self.detector, "disk_radius_px"):
            # apparent_disk_radius_px(good, tracked.rows, ...), its cap computed once
            self.detector.disk_radius_px = min(_median(good["semi_minor_px"].tolist()), cap)
        t4, c4 = time.perf_counter(), time.thread_time()
        rpm_rows = self._rpm_step(chunk, events, tracked.rows, tracked.centre_px)
        t5, c5 = time.perf_counter(), time.thread_time()
        for s, dt, dc in zip(STAGES, (t2 - t1, t1 - t0, t3 - t2, t4 - t3, t5 - t4),
                             (c2 - c1, c1 - c0, c3 - c2, c4 - c3, c5 - c4)):
            self.timings_s[s] += dt
            self.cpu_timings_s[s] += dc
        if len(dets) == 0 and n:
            self.warn_once("no_props", f"no propeller detected at t = {t_mid:.3f} s (later such chunks are not reported)")
        return ChunkResult(t_s=t_mid, events=events, detections=tracked.rows, rpm=rpm_rows,
                           centre_px=tracked.centre_px)

    def _rpm_step(self, chunk: EventChunk, events: np.ndarray, rows: np.ndarray, centre: np.ndarray) -> np.ndarray:
        bank = self.rpm_bank
        pid_col = rows["prop_id"]
        if len(rows):
            self._ever_tracked.update(pid_col.tolist())
            _record_positions(pid_col, rows["t_s"], rows["u_px"], rows["v_px"], self._hist, self._hist_n)
        box, cover = roi_boxes(pid_col, rows["bbox_x0"], rows["bbox_y0"], rows["bbox_x1"], rows["bbox_y1"],
                               float(centre[0]), float(centre[1]), bank.rings_per_prop, self.camera.width,
                               self.camera.height, bank.n_props)
        bank.add_chunk_boxes(chunk.t_start_us, chunk.t_end_us, events, box, cover)
        # Rows start once the first window lies inside the stream.
        if self._t_first_us is None:
            self._t_first_us = chunk.t_start_us
        if chunk.t_end_us - self._t_first_us < bank.n_window * bank.bin_us or self.n_chunks % self.config.rpm_every:
            return np.zeros(0, dtype=RPM_DTYPE)
        pids = sorted(self._ever_tracked)
        t_c, t_avail, raws, raw_sigmas = bank.measure_all([p - 1 for p in pids], chunk.t_end_us)
        uv = _positions_at(self._hist, self._hist_n, np.asarray(pids, dtype=np.int64), t_c).tolist()
        max_age = self.config.rpm_max_predict_ms * 1e-3 + 1e-9
        records = []
        n_valid = 0
        for pid, raw, raw_sigma, (u, v) in zip(pids, raws.tolist(), raw_sigmas.tolist(), uv):
            kf = bank.kf[pid - 1]
            accepted = kf.update(t_c, raw)
            fresh = kf.initialised and (t_c - kf.t_last_accept) <= max_age
            valid = bool(fresh and (accepted or not math.isfinite(raw)))
            n_valid += valid
            records.append((t_c, t_avail, pid, u, v, raw, kf.x, kf.sigma, valid, raw_sigma))
        out = np.array(records, dtype=RPM_DTYPE) if records else np.zeros(0, dtype=RPM_DTYPE)
        self.n_rpm_rows += len(out)
        self.n_rpm_valid += n_valid
        return out

    def finish(self) -> ChunkResult:
        """Flush at the end of the stream. Estimates are emitted as each chunk completes, so
        nothing is pending; this closes the run and reports what went wrong once."""
        t = (self._last_t_end_us or 0) * 1e-6
        if self.n_chunks and not self._ever_tracked:
            self.warn_once("never", "no propeller was tracked in the whole log; rpm.csv has no rows")
        return ChunkResult(t_s=t, centre_px=self.tracker.centre_px.copy())
