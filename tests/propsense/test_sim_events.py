"""Events of the simulator: blade frequency, ground under ego-motion, sensor bounds, order."""

from dataclasses import replace

import numpy as np

from propsense.sim import SCENARIOS, build_flight
from propsense.sim.camera import project
from propsense.sim.scenarios import Scenario
from propsense.sim.vehicle import x500

RES = (320, 180)
CALM = dict(turbulence_mps=0.0, mean_wind_mps=(0.0, 0.0, 0.0), torque_turbulence_nm=0.0)


def _events(flight, duration_s):
    chunks = list(flight.renderer.stream(int(duration_s * 1e6)))
    return np.concatenate(chunks) if chunks else np.zeros(0, dtype=[("t", "<i8")])


def _hub_pixels(flight, t_s):
    r = flight.renderer
    R_wc, o_wc = r.camera_pose([t_s])
    R_wb, p_wb = r.target_pose([t_s])
    hubs = np.asarray(flight.params.motor_positions, float).copy()
    hubs[:, 2] = flight.params.geometry.rotor_z
    uv, _ = project(r.cam, (hubs @ R_wb[0].T + p_wb[0] - o_wc[0]) @ R_wc[0])
    depth = ((p_wb[0] - o_wc[0]) @ R_wc[0])[2]
    return uv, depth


def test_propeller_event_rate_peaks_at_blade_passage_frequency():
    """The event count of one propeller's region has its spectral peak at blades x its true rotation rate.

    The centre of mass is moved 2 cm forward, so in hover the front motors spin about 12 %
    faster than the rear ones: each region's peak must be its own motor's frequency.
    """
    params = replace(x500(), com_offset_m=(0.02, 0.0, 0.0))
    sc = Scenario("hover_probe", "", SCENARIOS["hover_gusts"].path, SCENARIOS["hover_gusts"].observer, **CALM)
    duration = 0.6
    flight = build_flight(sc, duration_s=duration, seed=3, resolution=RES, noise="paper", params=params)
    ev = _events(flight, duration)
    tr = flight.trajectory
    win = (tr.t_s >= 0.1) & (tr.t_s < duration)
    f_rot = tr.omega[win].mean(axis=0) / (2 * np.pi)
    assert np.ptp(f_rot) > 4.0  # the motors really differ
    uv, depth = _hub_pixels(flight, 0.35)
    radius_px = flight.params.propeller_radius_m * flight.renderer.cam.focal_px / depth
    fs = 20_000.0
    for m in range(4):
        d = np.hypot(ev["x"] - uv[m, 0], ev["y"] - uv[m, 1])
        sel = ev[(d > 0.35 * radius_px) & (d < 0.85 * radius_px) & (ev["t"] >= 100_000)]
        counts = np.bincount(((sel["t"] - 100_000) * fs * 1e-6).astype(int), minlength=int((duration - 0.1) * fs))
        spec = np.abs(np.fft.rfft(counts - counts.mean()))
        freqs = np.fft.rfftfreq(len(counts), 1 / fs)
        band = (freqs > 50) & (freqs < 1000)
        peak = freqs[band][np.argmax(spec[band])]
        expected = flight.params.blades * f_rot[m]
        # FFT bins are 2 Hz apart; the other motors' blade passage is >= 15 Hz away
        assert abs(peak - expected) <= 2.0, (m, peak, expected)


def test_still_observer_without_noise_gives_no_ground_events():
    flight = build_flight("hover_gusts", duration_s=0.3, seed=4, resolution=RES, noise="none", observer_still=True,
                          with_target=False)
    assert len(_events(flight, 0.3)) == 0
    # the same ground seen by a drifting, oscillating observer does produce events
    moving = build_flight("hover_gusts", duration_s=0.3, seed=4, resolution=RES, noise="none", with_target=False)
    ev = _events(moving, 0.3)
    assert len(ev) > 500
    assert 0.2 < ev["p"].mean() < 0.8


def test_events_inside_sensor_sorted_and_disks_dominate():
    base = SCENARIOS["out_of_frame"]
    # the target sits at the image's edge, half of it outside the sensor
    edge = Scenario("edge", "", lambda t: (np.tile([0.0, -2.4, 8.0], (len(t), 1)), np.zeros_like(t)),
                    base.observer, **CALM)
    for sc in ("validation", edge):
        flight = build_flight(sc, duration_s=0.3, seed=5, resolution=RES, noise="high")
        chunks = list(flight.renderer.stream(300_000))
        ev = np.concatenate(chunks)
        assert len(ev) > 1000
        assert ev["x"].max() < RES[0] and ev["y"].max() < RES[1]
        assert (np.diff(ev["t"]) >= 0).all()
        assert ev["t"].min() >= 0 and ev["t"].max() < 300_000
        for a, b in zip(chunks[:-1], chunks[1:]):
            assert a["t"][-1] <= b["t"][0]
    s = flight.renderer.stats
    assert s.target_events > 0
    flight = build_flight("validation", duration_s=0.3, seed=5, resolution=RES, noise="paper")
    _events(flight, 0.3)
    s = flight.renderer.stats
    assert s.target_events > 1.5 * (s.ground_events + s.noise_events)
    assert s.ground_events > 0 and s.noise_events > 0


def test_same_seed_same_events_other_seed_differs():
    runs = []
    for seed in (7, 7, 8):
        flight = build_flight("lateral_sweep", duration_s=0.2, seed=seed, resolution=RES, noise="paper")
        runs.append(_events(flight, 0.2))
    assert np.array_equal(runs[0], runs[1])
    assert not (len(runs[0]) == len(runs[2]) and np.array_equal(runs[0], runs[2]))
