"""RPM rows reach the estimators per motor, causally for online back-ends, centre-stamped offline."""

import numpy as np
import pytest

from propsense.config import parse_meta
from propsense.estimation import YAW_HOLD_S, motor_of_detections, omega_per_motor, rpm_delay_s, target_heading
from propsense.flightlog import PoseTrajectory
from propsense.records import DETECTION_DTYPE, MEASUREMENT_DTYPE, RPM_DTYPE


def _observer_still(yaw=0.0):
    t = np.linspace(0.0, 1.0, 101)
    q = np.tile([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)], (len(t), 1))
    return PoseTrajectory(t, np.tile([0, 0, 10.0], (len(t), 1)), q)


def _detections_square(times, meta):
    # Downward camera, yaw 0: image right = east... here FCU right (-y); image up = forward (+x).
    # Motor 1 front-right -> image top-right, 3 front-left -> top-left, 2 rear-left -> bottom-left, 4 rear-right.
    uv = {1: (700, 300), 3: (580, 300), 2: (580, 420), 4: (700, 420)}
    rows = []
    for t in times:
        for pid, (u, v) in zip([11, 13, 12, 14], [uv[1], uv[3], uv[2], uv[4]]):
            r = np.zeros(1, DETECTION_DTYPE)[0]
            r["t_s"], r["prop_id"], r["u_px"], r["v_px"], r["valid"] = t, pid, u, v, True
            rows.append(r)
    return np.array(rows, dtype=DETECTION_DTYPE)


def test_detections_map_to_motors(tmp_path, minimal_meta):
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    det = _detections_square([0.005, 0.015], meta)
    _, motor = motor_of_detections(det, meta, _observer_still())
    assert list(motor[:4]) == [1, 3, 2, 4]


def test_causal_uses_only_available_rows_and_batch_interpolates(tmp_path, minimal_meta):
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    det = _detections_square([0.0], meta)
    _, motor = motor_of_detections(det, meta, _observer_still())
    rpm = np.zeros(2, RPM_DTYPE)
    rpm["prop_id"] = 11  # -> motor 1
    rpm["t_s"] = [0.10, 0.20]  # window centres
    rpm["t_avail_s"] = [0.15, 0.25]  # window ends
    rpm["rpm"] = [6000.0, 6600.0]
    rpm["valid"] = True
    t = np.array([0.14, 0.15, 0.20, 0.24])
    causal = omega_per_motor(t, rpm, det, motor, [1, 2, 3, 4], causal=True)
    centre = omega_per_motor(t, rpm, det, motor, [1, 2, 3, 4], causal=False)
    to_rpm = 60 / (2 * np.pi)
    np.testing.assert_allclose(causal[:, 0] * to_rpm, [np.nan, 6000, 6000, 6000], equal_nan=True)
    np.testing.assert_allclose(centre[:, 0] * to_rpm, [6240, 6300, 6600, 6600])
    assert np.all(np.isnan(causal[:, 1:])) and np.all(np.isnan(centre[:, 1:]))



def test_centre_stamped_speeds_are_not_interpolated_across_a_long_hole(tmp_path, minimal_meta):
    """Offline, a speed is interpolated between the rows on either side only when each is at
    most ``max_age_s`` away: across a 0.5 s hole (a propeller out of view) the straight line
    between its ends is no measurement of the speed, and differenced against the other motors
    it would be read as a torque. Inside the hole the speed is unknown (NaN), as online."""
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    det = _detections_square([0.0], meta)
    _, motor = motor_of_detections(det, meta, _observer_still())
    rpm = np.zeros(4, RPM_DTYPE)
    rpm["prop_id"] = 11  # -> motor 1
    rpm["t_s"] = [0.10, 0.15, 0.65, 0.70]  # a 0.5 s hole between 0.15 and 0.65
    rpm["t_avail_s"] = rpm["t_s"] + 0.05
    rpm["rpm"] = [6000.0, 6100.0, 7100.0, 7200.0]
    rpm["valid"] = True
    t = np.array([0.05, 0.125, 0.2, 0.4, 0.6, 0.675, 0.75, 0.85])
    centre = omega_per_motor(t, rpm, det, motor, [1, 2, 3, 4], causal=False, max_age_s=0.1)
    to_rpm = 60 / (2 * np.pi)
    np.testing.assert_allclose(centre[:, 0] * to_rpm, [6000, 6050, np.nan, np.nan, np.nan, 7150, 7200, np.nan],
                               equal_nan=True)


def _yaw_measurements(times, yaw_deg, valid=True):
    m = np.zeros(len(times), MEASUREMENT_DTYPE)
    m["t_s"], m["yaw_deg"], m["yaw_valid"] = times, yaw_deg, valid
    return m


def test_measured_yaw_turns_the_motor_assignment(tmp_path, minimal_meta):
    """The target measured at yaw 90° (facing the observer's left): the layout turns with it,
    so the image's top-left propeller is the front-right motor; with no valid yaw the
    observer's heading is assumed as before."""
    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    det = _detections_square([0.005], meta)
    _, motor = motor_of_detections(det, meta, _observer_still(), _yaw_measurements([0.0], [90.0]))
    # the layout turned +90° (counter-clockwise from above): front-right -> front-left place, ...
    assert list(motor[:4]) == [4, 1, 3, 2]
    _, motor = motor_of_detections(det, meta, _observer_still(), _yaw_measurements([0.0], [90.0], valid=False))
    assert list(motor[:4]) == [1, 3, 2, 4]


def test_target_heading_holds_the_newest_yaw_causally():
    obs = _observer_still(yaw=0.3)
    m = _yaw_measurements([0.1, 0.2, 0.3], [10.0, 20.0, np.nan])
    t = np.array([0.05, 0.1, 0.15, 0.25, 0.2 + YAW_HOLD_S + 0.01])
    got = target_heading(t, m, obs)
    np.testing.assert_allclose(got, np.radians([np.degrees(0.3), 10.0, 10.0, 20.0, np.degrees(0.3)]))


def test_a_band_floor_peak_is_dropped_before_either_look_up(tmp_path, minimal_meta):
    """Four propellers near 5000 RPM and one row at the FFT band's floor (1500 RPM, Ω² ratio
    0.09): with the estimators' gate the wrong row is dropped, so motor 1 keeps its previous
    speed (causal) or its neighbours' interpolation (centre-stamped); without it, it is used."""
    from propsense.estimation import consistent_rpm_rows

    meta = parse_meta(minimal_meta, tmp_path / "meta.toml")
    det = _detections_square([0.0], meta)
    _, motor = motor_of_detections(det, meta, _observer_still())
    times = np.array([0.10, 0.11, 0.12])
    rows = []
    for k, t in enumerate(times):
        for pid, value in zip([11, 13, 12, 14], [5000.0 if k != 1 else 1500.0, 5100.0, 4950.0, 5050.0]):
            r = np.zeros(1, RPM_DTYPE)[0]
            r["t_s"], r["t_avail_s"], r["prop_id"], r["rpm"], r["valid"] = t, t + 0.05, pid, value, True
            rows.append(r)
    rpm = np.array(rows, RPM_DTYPE)
    keep = consistent_rpm_rows(rpm["t_s"], rpm["rpm"], 2.0)
    assert list(np.flatnonzero(~keep)) == [4]
    to_rpm = 60 / (2 * np.pi)
    centre = omega_per_motor(np.array([0.11]), rpm, det, motor, [1, 2, 3, 4], causal=False, gate_ratio=2.0)
    causal = omega_per_motor(np.array([0.165]), rpm, det, motor, [1, 2, 3, 4], causal=True, gate_ratio=2.0)
    ungated = omega_per_motor(np.array([0.165]), rpm, det, motor, [1, 2, 3, 4], causal=True)
    assert np.isclose(centre[0, 0] * to_rpm, 5000.0) and np.isclose(causal[0, 0] * to_rpm, 5000.0)
    assert np.isclose(ungated[0, 0] * to_rpm, 1500.0)


def test_rpm_delay_is_half_the_fft_window_of_the_valid_rows():
    """A row centred at t_s becomes known at t_avail_s, half the FFT window later: the delay
    the fixed-lag re-stamps the causal speeds by. Invalid rows do not count; none: 0."""
    rpm = np.zeros(5, RPM_DTYPE)
    rpm["t_s"] = np.arange(5) * 0.01
    rpm["t_avail_s"] = rpm["t_s"] + 0.05
    rpm["valid"] = True
    rpm["t_avail_s"][0] = rpm["t_s"][0] + 9.0
    rpm["valid"][0] = False
    assert np.isclose(rpm_delay_s(rpm), 0.05)
    rpm["valid"] = False
    assert rpm_delay_s(rpm) == 0.0


def test_the_causal_rpm_gate_uses_only_rows_known_by_then():
    """Online, a row's fate can depend only on the rows known when it becomes known: each
    decision from the whole table equals the decision from the table cut at that row's
    ``t_avail_s``. Random speeds with band-floor outliers and a step change later, so that the
    two-sided window (the centre-stamped look-up's) does judge some rows by their future."""
    from propsense.estimation import consistent_rpm_rows

    rng = np.random.default_rng(3)
    t = np.repeat(0.005 + 0.01 * np.arange(60), 4)
    rpm = np.where(t < 0.3, 5000.0, 2800.0) * (1 + 0.01 * rng.standard_normal(len(t)))
    rpm[rng.choice(len(t), 12, replace=False)] = 1500.0
    t_avail = t + 0.05
    def decisions(causal):
        whole = consistent_rpm_rows(t_avail, rpm, 2.0, causal=causal)
        cut = [consistent_rpm_rows(t_avail[t_avail <= t_avail[i]], rpm[t_avail <= t_avail[i]], 2.0,
                                   causal=causal)[-1] for i in range(3, len(t), 4)]
        return whole, list(whole[3::4]), cut

    whole, from_whole, from_cut = decisions(causal=True)
    assert from_whole == from_cut
    assert not whole[rpm == 1500.0].any()
    _, from_whole, from_cut = decisions(causal=False)  # the ±50 ms window looks ahead: the case tells
    assert from_whole != from_cut


def test_holes_in_the_chunk_grid_are_filled_with_invalid_rows():
    from propsense.errors import PropsenseError
    from factors import MAX_STEP_S
    from propsense.estimation import fill_chunk_holes
    from propsense.records import REASON_NO_ROW

    m = np.zeros(6, MEASUREMENT_DTYPE)
    m["t_s"] = [0.005, 0.015, 0.025, 0.065, 0.075, 0.085]  # 0.035, 0.045, 0.055 missing
    m["px"], m["pos_valid"] = 1.0, True
    out = fill_chunk_holes(m)
    np.testing.assert_allclose(out["t_s"], 0.005 + 0.01 * np.arange(9), atol=1e-12)
    filled = out["reason"] == REASON_NO_ROW
    assert filled.sum() == 3 and not out["pos_valid"][filled].any() and not out["bz_valid"][filled].any()
    assert np.isnan(out["px"][filled]).all() and (out["px"][~filled] == 1.0).all()
    assert fill_chunk_holes(out) is out  # nothing left to fill
    m["t_s"][3:] += MAX_STEP_S
    with pytest.raises(PropsenseError, match=r"fe/measurements.csv: column 't_s' jumps 60\.0 s, from 0\.025 to 60\.065"):
        fill_chunk_holes(m, "fe/measurements.csv")
    with pytest.raises(PropsenseError, match="jumps 100.0 s"):  # refused however short the table
        fill_chunk_holes(_times(m, [0.0, 100.0]))
    few = _times(m, [0.005, 0.015, 5.005])  # two steps: no grid to read (the median would be 2.5 s)
    assert fill_chunk_holes(few) is few


def _times(template, times):
    rows = np.repeat(template[:1], len(times))
    rows["t_s"] = times
    return rows
