"""Every parameter of the events -> RPM frontend, with its unit and default.

Parameters were tuned on the simulator's ``validation`` scenario only (as the paper tunes on
its validation sequence); the test scenarios were never used for tuning.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from propsense.errors import ConfigError

DETECTORS = ("cc", "hdbscan")
FILTER_MODES = ("stc", "baf", "none")
RPM_METHODS = ("refined", "paper")
ROI_MODES = ("quadrants", "outer_quadrant")


@dataclass
class FrontendConfig:
    """Frontend parameters (units in the names or in the comments).

    Noise filter (paper Sec. III-B, "spatio-temporal contrast filtering")
        ``filter_mode``: ``"stc"`` — an event passes when at least ``filter_min_support`` of its
        8 neighbouring pixels fired an event *of the same polarity* within ``filter_window_us``
        (a contrast edge moving across the sensor keeps its polarity along the edge);
        ``"baf"`` — the classic background-activity filter (Delbruck): an event passes when
        any of its 8 neighbours fired, of either polarity, within the window (what
        dv-processing's ``BackgroundActivityNoiseFilter`` does); ``"none"`` passes everything.
        The last-timestamp map of every pixel carries across chunks.
    Event frames (Sec. III-B)
        one frame per chunk (the chunk length is the iterator's, 10 ms by default); counts
        are accumulated on a grid of ``frame_cell_px`` x ``frame_cell_px`` pixel cells (by default
        derived from ``max_range_m``, as the detector's other pixel thresholds: see
        :func:`frontend.frontend.pixel_scale`).
    Detection (Sec. III-B.1 and III-B.2) — see :mod:`frontend.detection`.
    Tracking (Sec. III-C) — Norfair, Euclidean distance on centroids, see :mod:`frontend.tracking`.
    Frequency (Sec. III-D) — see :mod:`frontend.rpm`.
    """

    detector: str = "cc"  # "cc" connected components | "hdbscan"

    # --- noise filter
    filter_mode: str = "stc"
    filter_window_us: int = 2000  # [µs] neighbourhood support window
    filter_min_support: int = 1  # [neighbours] needed for "stc"

    # --- pixel scale: the detector is sized for the farthest target it must see; its pixel thresholds
    # (frame cell, blob area gate, re-detection gates, least morphology radius) follow from the apparent
    # propeller radius there, r_far = f R / max_range_m (frontend.frontend.pixel_scale), so they carry over
    # between resolutions and lenses. At 1280x720 (f = 1030 px, R = 0.127 m: r_far = 10.9 px) they equal the
    # fixed values tuned before (2 px cells, 150 px², 6 px, 200 events); at 640x360 fixed ones lost the
    # target beyond ~7 m (README, frontend).
    max_range_m: float = 12.0  # [m] farthest observer-target distance the CC detector and re-detection look for

    # --- event frame
    frame_cell_px: int = 0  # [px] side of the square cell the frame counts events in; 0: the largest whole
    #                         number of px (at most 2, the tuned cell) keeping r_far frame_cells_per_far_radius
    #                         cells or more (2 at 1280x720, 1 at 640x360)
    frame_cells_per_far_radius: float = 5.0  # [cells] so that the 1-cell morphology floor stays within
    #                                          cc_erosion_fraction (0.2) of every disk in range

    # --- connected-components detector
    cc_density_radius_cells: int = 0  # [cells] the density map averages counts over (2r+1)² cells (0: none)
    cc_min_events_per_cell: float = 1.0  # [events/cell/chunk] mean density for a cell to be "on"
    cc_erosion_cells: int = 1  # [cells] least radius of the erosion (and of the dilation restoring the blob)
    cc_erosion_fraction: float = 0.2  # erosion radius as a fraction of the tracked disks' radius (0: fixed)
    cc_closing_fraction: float = 0.15  # closing radius (before the erosion), same convention
    cc_full_frame_every: int = 10  # [chunks] 0: CC on the whole frame; N: only around the four tracked
    #                               propellers (their boxes + a disk radius), the whole frame every N-th chunk and
    #                               whenever fewer than four are tracked (validation, 10 s: MAPE 0.99 -> 0.92 %,
    #                               CC recall at 3-4 m 0.77 -> 0.86, test scenarios unchanged; speed the same
    #                               within the machine's noise; was 0)
    cc_redetect_every: int = 10  # [chunks] 0: CC on every chunk; N: CC every N-th chunk (and whenever fewer than
    #                             four propellers are tracked), re-detection in the tracked ellipses in between
    cc_kernel: str = "ellipse"  # structuring element: "ellipse" (disc) | "rect" (square: 3-4x faster morphology)
    cc_min_area_fill: float = 0.6  # blobs whose eroded area is below this fraction of the eroded area of a disk
    #                                at max_range_m, π (r_far − cc_erosion_cells · cell)², are not propellers
    #                                (a fixed 150 px² before: a 640x360 disk beyond 7.3 m eroded below it)
    cc_max_area_px: float = 60000.0  # [px²] larger blobs are not one propeller

    # --- HDBSCAN detector
    hdbscan_max_points: int = 1500  # [events] subsample of the chunk's events fed to HDBSCAN (1000: ~1.3x faster, but
    #                                 its cluster boxes jitter more when HDBSCAN runs on every chunk)
    hdbscan_min_cluster_size: int = 40  # [points]
    hdbscan_min_samples: int = 10  # [points]
    hdbscan_min_major_px: float = 6.0  # [px] clusters with a smaller PCA semi-major axis are rejected
    hdbscan_min_events: int = 200  # [events] (subsample count scaled to the chunk) to keep a cluster
    hdbscan_full_every: int = 20  # [chunks] HDBSCAN on the whole chunk every N-th chunk (and whenever fewer
    #                               than four propellers are tracked); in between, each tracked propeller is
    #                               re-detected from the events inside its grown ellipse (1: HDBSCAN every chunk)

    # --- re-detection between full detections (cc_redetect_every, hdbscan_full_every)
    # (events of a disk scale with its area, its axes with its radius: both relative to the disk at max_range_m)
    redetect_min_event_density: float = 0.536  # [events/px²] per chunk over that disk's area π r_far², in a tracked
    #                                            propeller's grown ellipse to re-detect it (200 events at 1280x720)
    redetect_min_major_fraction: float = 0.55  # least semi-major axis of a re-detected propeller, over r_far
    #                                            (6 px at 1280x720)

    # --- detections handed to the tracker
    max_detections: int = 8  # keep the largest (by event count)

    # --- tracking
    track_distance_threshold_px: float = 60.0  # [px] Norfair gate on the centroid distance
    track_hit_counter_max: int = 10  # [chunks] a missed track survives (predicted) this long
    track_id_min_hits: int = 2  # [chunks] a track needs this many detections before taking an ID

    # --- frequency estimation
    rpm_method: str = "refined"  # "paper": plain Hann FFT + parabolic peak; "refined": see rpm.py
    # "outer_quadrant": the paper's one sub-quadrant (the one away from the quadrotor centre);
    # "quadrants": the four sub-quadrants combined coherently (see rpm.py) — 0.29% MAPE with
    # true hub boxes on `validation`, but it needs well-centred boxes (README, frontend)
    rpm_roi: str = "outer_quadrant"
    rpm_bin_us: int = 250  # [µs] time bin of the event-count signal (4 kHz sampling)
    rpm_window_ms: float = 100.0  # [ms] sliding FFT window (several blade passages)
    rpm_zero_pad: int = 8  # "refined": FFT length = zero_pad x window
    rpm_min: float = 1500.0  # [RPM] search band
    rpm_max: float = 15000.0  # [RPM]
    rpm_min_window_events: int = 300  # [events] in the ROI over the window for a valid peak
    rpm_min_peak_ratio: float = 5.0  # peak magnitude over the band's median magnitude for a valid peak (4: far
    #                                  disks of few events gave band-floor peaks, ~1600 RPM, on validation)
    rpm_kf_process_rpm_per_sqrt_s: float = 300.0  # [RPM/√s] random-walk process noise density
    rpm_kf_measurement_sigma_rpm: float = 30.0  # [RPM] 1σ of one raw FFT measurement
    rpm_peak_sigma_scale: float = 2.5  # rpm.csv's rpm_raw_sigma = this · 60 / (blades · window · peak ratio)
    #                                    (frontend.rpm.peak_rpm_sigma; fitted on the tuning flights)
    rpm_kf_gate_sigma: float = 5.0  # [σ] innovations beyond this are rejected as outliers
    rpm_kf_reset_after: int = 5  # consecutive rejections after which the filter re-initialises
    rpm_max_predict_ms: float = 30.0  # [ms] rows stay valid this long after the last accepted measurement
    rpm_every: int = 1  # [chunks] spectra, Kalman updates and rpm.csv rows every N-th chunk (the counts are
    #                     binned on every chunk; each row is still stamped at its own window's centre): 2 gives
    #                     rows at 50 Hz with 10 ms chunks and halves the FFT work

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def bad(name: str, why: str):
            raise ConfigError(f"frontend parameter '{name}' {why}")

        if self.detector not in DETECTORS:
            bad("detector", f"must be one of {', '.join(DETECTORS)}; got {self.detector!r}")
        if self.filter_mode not in FILTER_MODES:
            bad("filter_mode", f"must be one of {', '.join(FILTER_MODES)}; got {self.filter_mode!r}")
        if self.rpm_method not in RPM_METHODS:
            bad("rpm_method", f"must be one of {', '.join(RPM_METHODS)}; got {self.rpm_method!r}")
        if self.cc_kernel not in ("ellipse", "rect"):
            bad("cc_kernel", f"must be ellipse or rect; got {self.cc_kernel!r}")
        if self.rpm_roi not in ROI_MODES:
            bad("rpm_roi", f"must be one of {', '.join(ROI_MODES)}; got {self.rpm_roi!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v < 0:
                bad(f.name, f"must be >= 0, got {v!r}")
        for name in ("filter_window_us", "max_range_m", "frame_cells_per_far_radius", "rpm_bin_us", "rpm_window_ms", "rpm_zero_pad",
                     "rpm_min", "rpm_max", "hdbscan_max_points", "hdbscan_min_cluster_size",
                     "hdbscan_full_every", "rpm_every"):
            if getattr(self, name) <= 0:
                bad(name, "must be > 0")
        if self.rpm_max <= self.rpm_min:
            bad("rpm_max", "must exceed rpm_min")

    def as_dict(self) -> dict:
        return asdict(self)
