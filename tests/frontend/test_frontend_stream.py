"""The whole frontend on synthetic streams: RPM accuracy and stamping, and bad input."""

import logging

import numpy as np
import pytest

from frontend import ChunkResult, Frontend, FrontendConfig
from propsense.events import EVENT_DTYPE, EventChunk

CENTRES = [(400, 160), (240, 160), (240, 320), (400, 320)]
RPMS = [5000.0, 5400.0, 5800.0, 6200.0]


def run(fe, chunks):
    out = [fe.process(c) for c in chunks]
    out.append(fe.finish())
    return out


def rows_of(results, field):
    return np.concatenate([getattr(r, field) for r in results])


@pytest.mark.parametrize("detector,full_every,redetect_every",
                         [("cc", 0, 1), ("cc", 10, 1), ("cc", 0, 10), ("hdbscan", 0, 1), ("hdbscan", 0, 10)])
def test_constant_rpm_recovered_per_propeller(camera, vehicle, synth, detector, full_every, redetect_every):
    rng = np.random.default_rng(11)
    ev = synth.quad_stream(rng, CENTRES, RPMS, duration_s=0.3)
    fe = Frontend(camera, vehicle, FrontendConfig(detector=detector, cc_full_frame_every=full_every,
                                                  cc_redetect_every=redetect_every, hdbscan_full_every=redetect_every))
    if full_every:  # the detector then works on a window around the tracked propellers
        crops = []
        orig = fe._crop_cells
        fe._crop_cells = lambda: crops.append(orig()) or crops[-1]
    n_full = [0]
    orig_detect = fe.detector.detect
    fe.detector.detect = lambda *a: n_full.__setitem__(0, n_full[0] + 1) or orig_detect(*a)
    res = run(fe, synth.chunks_of(ev))
    assert all(isinstance(r, ChunkResult) for r in res)
    rpm = rows_of(res, "rpm")
    assert set(rpm["prop_id"]) == {1, 2, 3, 4}
    for pid, truth in zip((1, 2, 3, 4), RPMS):
        r = rpm[(rpm["prop_id"] == pid) & rpm["valid"]]
        assert len(r) >= 15  # 30 chunks minus the 10 that fill the first window
        # 0.3% of RPM: ~1/8 of the 10 Hz FFT bin at these rates.
        assert np.all(np.abs(r["rpm"] / truth - 1) < 3e-3)
        assert np.all(np.abs(r["rpm_raw"] / truth - 1) < 3e-3)
        np.testing.assert_allclose(r["t_avail_s"] - r["t_s"], 0.05, atol=1e-9)
        u, v = CENTRES[pid - 1]
        assert np.all(np.hypot(r["u_px"] - u, r["v_px"] - v) < 2.0)
    assert all(fe.timings_s[s] > 0 for s in ("filter", "detect", "track", "rpm"))
    if full_every:
        assert sum(c is not None for c in crops) > 0.7 * len(crops)
    n_chunks = len(res) - 1
    if redetect_every > 1:  # full detections on every 10th chunk once the four are tracked, re-detection between
        assert n_full[0] <= n_chunks // redetect_every + 3
    else:
        assert n_full[0] == n_chunks


def test_estimate_is_stamped_at_the_window_centre(camera, vehicle, synth):
    # RPM ramps 5000 -> 6000 over 0.4 s (0.25 %/ms, a manoeuvre-like rate): the estimate must
    # match the truth at its t_s (window centre), not at t_avail_s (window end).
    ramp = lambda t: 5000.0 + 2500.0 * t  # noqa: E731
    rng = np.random.default_rng(4)
    parts = [synth.rotor_events(rng, c, 22.0, ramp, 2, 0, 400_000) for c in CENTRES]
    ev = synth.merge(*parts, synth.noise_events(rng, 20000, 640, 480, 0, 400_000))
    fe = Frontend(camera, vehicle, FrontendConfig())
    rpm = rows_of(run(fe, synth.chunks_of(ev)), "rpm")
    r = rpm[rpm["valid"] & np.isfinite(rpm["rpm_raw"])]
    err_centre = np.abs(r["rpm_raw"] - ramp(r["t_s"])).mean()
    err_end = np.abs(r["rpm_raw"] - ramp(r["t_avail_s"])).mean()
    assert err_end > 100.0  # 50 ms of a 2500 RPM/s ramp: 125 RPM
    assert err_centre < 0.25 * err_end


def test_bad_input_is_survived_with_one_warning(camera, vehicle, synth, caplog):
    rng = np.random.default_rng(9)
    fe = Frontend(camera, vehicle, FrontendConfig())
    chunks = []
    # 1) 5 chunks of noise only (no propeller in the region), 2) empty chunks,
    t = 0
    for _ in range(5):
        chunks.append(EventChunk(t, t + 10_000, synth.noise_events(rng, 20000, 640, 480, t, t + 10_000)))
        t += 10_000
    for _ in range(5):
        chunks.append(EventChunk(t, t + 10_000, np.zeros(0, dtype=EVENT_DTYPE)))
        t += 10_000
    # 3) a chunk with a million events (uniform flood), 4) propellers, one out of frame.
    chunks.append(EventChunk(t, t + 10_000, synth.noise_events(rng, 1e8, 640, 480, t, t + 10_000)))
    t += 10_000
    ev = synth.quad_stream(rng, [(400, 160), (240, 160), (240, 320), (700, 320)], RPMS, duration_s=0.2, t0_us=t)
    chunks += list(synth.chunks_of(ev, t0_us=t, t1_us=t + 200_000))
    with caplog.at_level(logging.WARNING, logger="propsense.frontend"):
        res = run(fe, chunks)
    assert len(chunks[10].events) > 900_000
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("empty chunk" in m for m in msgs) == 1
    assert sum("no propeller detected" in m for m in msgs) == 1
    # Nothing valid before the propellers appear.
    for r in res[:11]:
        assert not r.rpm["valid"].any() and not r.detections["valid"].any()
        assert len(r.rpm) == 0 or not np.isfinite(r.rpm["rpm"]).any()
    rpm = rows_of(res, "rpm")
    assert set(rpm["prop_id"][rpm["valid"]]) == {1, 2, 3}  # the out-of-frame one never appears
    assert not np.isfinite(res[-1].centre_px).all() or np.all(np.abs(res[-1].centre_px - (320, 240)) < 100)


def test_lost_propeller_turns_invalid(camera, vehicle, synth):
    rng = np.random.default_rng(2)
    ev = synth.quad_stream(rng, CENTRES, RPMS, duration_s=0.25)
    chunks = list(synth.chunks_of(ev))
    # Then prop at CENTRES[0] stops producing events (left the frame).
    rest = synth.quad_stream(rng, CENTRES[1:], RPMS[1:], duration_s=0.3, t0_us=250_000)
    chunks += list(synth.chunks_of(rest, t0_us=250_000, t1_us=550_000))
    fe = Frontend(camera, vehicle, FrontendConfig())
    res = run(fe, chunks)
    last = res[-2].rpm
    assert set(last["prop_id"][last["valid"]]) == {2, 3, 4}
    assert not last["valid"][last["prop_id"] == 1].any()
