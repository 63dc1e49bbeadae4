"""CC detection of far (few-pixel) propeller disks: the detector's pixel thresholds follow from
the farthest target it looks for (frontend.frontend.pixel_scale), not from fixed pixel floors.

The synthetic quadrotor is seen straight from above at depth Z with the demo's 640x360 camera
(f = 515 px): four disks of radius r = f R / Z, joined to the centre plate by arms 2.6 cm wide
whose edges fire at 0.15 of the disks' event density per pixel (measured on the simulator's
``validation`` log at 640x360, 3.5-6.5 m: 0.25-0.44 events/px per 10 ms chunk on the arms,
3.3-4.5 on the disks), and the plate's outline likewise.
"""

import math

import numpy as np
import pytest

from frontend import Frontend, FrontendConfig
from frontend.detection import ConnectedComponentsDetector
from frontend.event_frame import accumulate_frame
from frontend.frontend import pixel_scale
from propsense.config import CameraConfig
from propsense.events import EVENT_DTYPE, EventChunk

F_PX = 515.0
WIDTH, HEIGHT = 640, 360
ARM_HALF_WIDTH_M = 0.013
PLATE_HALF_M = 0.075
ARM_DENSITY = 0.15  # arms' events per px over the disks'
RPM = 5000.0


def _segment_events(rng, p0, p1, half_width_px, per_px, t0_us, t1_us):
    """Events spread uniformly over the rectangle of half-width ``half_width_px`` along p0 -> p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.hypot(*(p1 - p0)))
    n = rng.poisson(per_px * length * 2 * half_width_px)
    along = (p1 - p0) / length
    normal = np.array([-along[1], along[0]])
    xy = p0 + rng.random(n)[:, None] * (p1 - p0) + rng.uniform(-half_width_px, half_width_px, n)[:, None] * normal
    ev = np.zeros(n, dtype=EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(t0_us, t1_us, n))
    ev["x"], ev["y"] = np.rint(xy[:, 0]), np.rint(xy[:, 1])
    ev["p"] = rng.integers(0, 2, n)
    return ev


def _quadrotor_events(synth, rng, vehicle, depth_m, t0_us, t1_us, centre=(320.0, 180.0)):
    """(events, hub pixels (4, 2), disk radius [px]) of the quadrotor at ``depth_m``."""
    k = F_PX / depth_m
    c = np.asarray(centre)
    hubs = np.array([c + k * np.array([m.position_m[1], -m.position_m[0]]) for m in vehicle.motors])
    r = k * vehicle.propeller_radius_m
    parts = [synth.rotor_events(rng, h, r, RPM + 200 * i, vehicle.blades, t0_us, t1_us) for i, h in enumerate(hubs)]
    # conftest's rotors fire every pixel of their disk once per blade edge: 2 B Ω / 2π events per px per second
    arm_per_px = ARM_DENSITY * 2 * vehicle.blades * RPM / 60.0 * (t1_us - t0_us) * 1e-6
    parts += [_segment_events(rng, c, h, k * ARM_HALF_WIDTH_M, arm_per_px, t0_us, t1_us) for h in hubs]
    corners = c + k * PLATE_HALF_M * np.array([(1, 1), (-1, 1), (-1, -1), (1, -1), (1, 1)])
    parts += [_segment_events(rng, a, b, 0.5, arm_per_px, t0_us, t1_us) for a, b in zip(corners[:-1], corners[1:])]
    ev = synth.merge(*parts)
    return ev[(ev["x"] < WIDTH) & (ev["y"] < HEIGHT)], hubs, r


def test_pixel_scale_gives_the_tuned_thresholds_at_full_resolution_and_finer_cells_below():
    cfg = FrontendConfig()
    full = pixel_scale(1030.0, 0.127, cfg)  # the IMX636 at 1280x720, where the fixed values were tuned
    assert full.far_radius_px == pytest.approx(1030.0 * 0.127 / 12.0)
    assert full.cell_px == 2
    # Blob areas are whole 2x2-px cells (multiples of 4 px²): within 4 px² of the tuned 150 the
    # same blobs pass the gate.
    assert abs(full.min_area_px - 150.0) < 4.0
    assert full.redetect_min_major_px == pytest.approx(6.0, abs=0.02)
    assert full.redetect_min_events == 200
    half = pixel_scale(F_PX, 0.127, cfg)
    assert half.cell_px == 1 and half.far_radius_px / half.cell_px >= cfg.frame_cells_per_far_radius
    # Eroded by one 1-px cell, a disk at 12 m keeps π (r_far − 1)²: the gate is the fill fraction of that.
    assert half.min_area_px == pytest.approx(0.6 * math.pi * (F_PX * 0.127 / 12.0 - 1.0) ** 2)
    assert pixel_scale(F_PX, 0.127, FrontendConfig(frame_cell_px=2)).cell_px == 2  # an explicit cell is kept


@pytest.mark.parametrize("depth_m", [7.0, 9.0, 11.0])
def test_four_small_disks_joined_by_arms_give_four_detections(synth, vehicle, depth_m):
    rng = np.random.default_rng(int(depth_m))
    cfg = FrontendConfig()
    scale = pixel_scale(F_PX, vehicle.propeller_radius_m, cfg)
    ev, hubs, r = _quadrotor_events(synth, rng, vehicle, depth_m, 0, 10_000)
    det = ConnectedComponentsDetector(scale.cell_px, cfg.cc_min_events_per_cell, cfg.cc_erosion_cells,
                                      scale.min_area_px, cfg.cc_max_area_px, 0, cfg.cc_erosion_fraction,
                                      cfg.cc_closing_fraction, min_disk_radius_px=scale.min_disk_radius_px)
    det.disk_radius_px = r
    rows = det.detect(accumulate_frame(ev, WIDTH, HEIGHT, scale.cell_px), ev, 0.005)
    assert len(rows) == 4
    # Each centroid on its hub: the ~3 events/px of a disk (n ≈ 3 π r² ≥ 300) scatter it by
    # r / (2 √n) < 0.2 px, and the arm stub the rim dilation gives back (≤ 2 px of a 1.5 px wide,
    # 0.15-density arm) moves it by < 0.05 px; 1 px is 5σ.
    err = np.hypot(rows["u_px"][:, None] - hubs[None, :, 0], rows["v_px"][:, None] - hubs[None, :, 1])
    assert sorted(err.argmin(axis=1)) == [0, 1, 2, 3]
    assert np.all(err.min(axis=1) < 1.0)
    # Semi-axes 2√λ of a uniform disk equal r; the erosion and the per-cell dilation restore the
    # rim to within one cell, and no arm or plate is attached (a merged pair would double a).
    assert np.all(np.abs(rows["semi_minor_px"] - r) < scale.cell_px + 0.1 * r)
    assert np.all(np.abs(rows["semi_major_px"] - r) < scale.cell_px + 0.15 * r)
    # The thresholds tuned at 1280x720 as fixed pixel values (2 px cells, 150 px²) do not separate these disks.
    fixed = ConnectedComponentsDetector(2, cfg.cc_min_events_per_cell, cfg.cc_erosion_cells, 150.0, cfg.cc_max_area_px,
                                        0, cfg.cc_erosion_fraction, cfg.cc_closing_fraction)
    fixed.disk_radius_px = r
    assert len(fixed.detect(accumulate_frame(ev, WIDTH, HEIGHT, 2), ev, 0.005)) < 4


def test_frontend_tracks_a_quadrotor_at_nine_metres_on_every_chunk(synth, vehicle):
    """The whole frontend (full CC, then re-detection in the tracked windows) keeps all four
    propellers of a quadrotor at 9 m (r = 7.3 px at 640x360) valid from the second chunk on
    (a track takes its ID at its second detection), each within 1 px of its hub."""
    camera = CameraConfig(width=WIDTH, height=HEIGHT, fx=F_PX, fy=F_PX, cx=320.0, cy=180.0)
    rng = np.random.default_rng(3)
    fe = Frontend(camera, vehicle, FrontendConfig())
    for k in range(12):
        ev, hubs, _ = _quadrotor_events(synth, rng, vehicle, 9.0, k * 10_000, (k + 1) * 10_000)
        rows = fe.process(EventChunk(k * 10_000, (k + 1) * 10_000, ev)).detections
        if k == 0:
            continue
        good = rows[rows["valid"]]
        assert len(good) == 4, f"chunk {k}"
        err = np.hypot(good["u_px"][:, None] - hubs[None, :, 0], good["v_px"][:, None] - hubs[None, :, 1])
        assert sorted(err.argmin(axis=1)) == [0, 1, 2, 3] and np.all(err.min(axis=1) < 1.0), f"chunk {k}"
