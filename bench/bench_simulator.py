r"""Speed and event rates of the simulator (``propsense.sim``).

1. Throughput: one scenario (default ``validation``) simulated into a flight log at the full
   1280x720, through the EVT3 writer, for each ``--duration`` (default 20 s and 60 s), each
   in a fresh process: events per second of wall time and of process CPU time, the event
   rate of the flight (events per simulated second), the run's peak RSS (the same for both
   lengths when memory is bounded).
   Baseline measured in the same run, on the same events: reading them back from the
   written EVT3 file with the project's reader (a pure decode pass). The ratio
   simulator / baseline is what to compare across machines.
2. Event rates: every scenario for a few seconds at 1280x720 (in memory, no file): events
   per simulated second split into target, ground and noise, CPU seconds per simulated
   second, and the RPM range over a whole 20 s flight (dynamics only).

3. ``--frame PATH``: an accumulated 10 ms event frame (default: the validation scenario at 6 s;
   ``--frame-scenario``, ``--frame-time``) as a PNG (ON blue, OFF red, both black), with each
   motor's true RPM and the target's centre.

Usage::

    .venv/bin/python bench/bench_simulator.py                       # 20 s and 60 s validation + 3 s of each scenario
    .venv/bin/python bench/bench_simulator.py --duration 20 60 --rates-duration 0
    .venv/bin/python bench/bench_simulator.py --duration 0 --rates-duration 0 --frame /tmp/frame.png
    .venv/bin/python bench/bench_simulator.py --duration 0 --rates-duration 0 --frame /tmp/occlusion.png \
        --frame-scenario body_occlusion --frame-time 5
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from propsense.sim import SCENARIOS, build_flight, fly_scenario, simulate  # noqa: E402


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def _throughput_run(scenario: str, duration: float, resolution, noise: str, seed: int) -> dict:
    """One throughput measurement, in its own process (so its peak RSS is this run's alone)."""
    import resource

    from propsense.flightlog import FlightLog

    # compile (or load) the kernels outside the measurement
    with tempfile.TemporaryDirectory() as tmp:
        simulate(Path(tmp) / "warm", scenario=scenario, duration_s=0.4, resolution=resolution, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        rss0 = _rss_mb()
        c0, w0 = time.process_time(), time.perf_counter()
        s = simulate(Path(tmp) / "log", scenario=scenario, duration_s=duration, seed=seed, resolution=resolution,
                     noise=noise, progress=False)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        peak_sim = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        c1, w1 = time.process_time(), time.perf_counter()
        n_read = sum(len(ch.events) for ch in FlightLog(s.path).iter_chunks())
        cpu_read, wall_read = time.process_time() - c1, time.perf_counter() - w1
        size_mb = (s.path / "events.raw").stat().st_size / 2**20
    return dict(events=s.events, event_rate=s.event_rate, target=s.target_events, ground=s.ground_events,
                noise=s.noise_events, cpu=cpu, wall=wall, n_read=n_read, cpu_read=cpu_read, wall_read=wall_read,
                size_mb=size_mb, rss0=rss0, peak_sim=peak_sim,
                peak_all=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def throughput(scenario: str, durations, resolution, noise: str, seed: int) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    peaks = []
    for duration in durations:
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            r = pool.submit(_throughput_run, scenario, duration, resolution, noise, seed).result()
        ev, cpu, wall = r["events"], r["cpu"], r["wall"]
        print(f"== throughput: {scenario}, {duration:g} s at {resolution[0]}x{resolution[1]}, noise {noise}")
        print(f"events            {ev:,}  ({r['event_rate'] / 1e6:.2f} Mev per simulated second; "
              f"target {r['target'] / duration / 1e6:.2f}, ground {r['ground'] / duration / 1e6:.2f}, "
              f"noise {r['noise'] / duration / 1e6:.2f})")
        print(f"simulator         {ev / wall / 1e6:.2f} Mev/s wall, {ev / cpu / 1e6:.2f} Mev/s CPU "
              f"({wall:.1f} s wall, {cpu:.1f} s CPU, including dynamics, ground truth and the EVT3 writer; "
              f"{wall / duration:.2f} s of wall per simulated second)")
        print(f"baseline (read)   {r['n_read'] / r['wall_read'] / 1e6:.2f} Mev/s wall, "
              f"{r['n_read'] / r['cpu_read'] / 1e6:.2f} Mev/s CPU (decoding the {r['size_mb']:.0f} MB EVT3 file "
              f"it wrote, same process)")
        print(f"ratio sim/read    {(ev / cpu) / (r['n_read'] / r['cpu_read']):.3f} (CPU), "
              f"{(ev / wall) / (r['n_read'] / r['wall_read']):.3f} (wall)")
        print(f"memory            RSS {r['rss0']:.0f} MB before the run, peak {r['peak_sim']:.0f} MB at its end "
              f"(a fresh process per run; the stream is written in blocks of at most 150 ms)")
        peaks.append((duration, r["peak_sim"]))
    if len(peaks) > 1:
        (d0, m0), (d1, m1) = peaks[0], peaks[-1]
        print("peak RSS by length " + ", ".join(f"{d:g} s: {m:.0f} MB" for d, m in peaks)
              + f" ({m1 - m0:+.0f} MB from {d0:g} s to {d1:g} s of flight)")


def rates(duration: float, resolution, noise: str, seed: int) -> None:
    print(f"== event rates: {duration:g} s of each scenario at {resolution[0]}x{resolution[1]}, noise {noise}")
    print(f"{'scenario':<20}{'Mev/s':>7}{'target':>8}{'ground':>8}{'noise':>7}  {'RPM min-max':>12}  "
          f"{'blade Hz':>9}  {'cpu s/s':>7}")
    for name in SCENARIOS:
        flight = build_flight(name, duration_s=duration, seed=seed, resolution=resolution, noise=noise)
        c0 = time.process_time()
        n = sum(len(ev) for ev in flight.renderer.stream(int(duration * 1e6)))
        cpu = time.process_time() - c0
        st = flight.renderer.stats
        # the RPM range over a whole default-length flight (dynamics only, cheap)
        rpm = fly_scenario(name, duration_s=max(duration, 20.0), seed=seed, noise=noise).rpm
        bp = rpm / 60 * flight.params.blades
        print(f"{name:<20}{n / duration / 1e6:>7.2f}{st.target_events / duration / 1e6:>8.2f}"
              f"{st.ground_events / duration / 1e6:>8.2f}{st.noise_events / duration / 1e6:>7.2f}  "
              f"{rpm.min():>5.0f}-{rpm.max():<6.0f}  {bp.min():>4.0f}-{bp.max():<4.0f}  {cpu / duration:>7.2f}")


def frame_png(path: str, scenario: str = "validation", t0: float = 6.0, window: float = 0.010,
              resolution=(1280, 720)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from propsense.sim.camera import project

    w, h = resolution
    f = build_flight(scenario, duration_s=t0 + window + 0.01, seed=0, resolution=resolution, noise="paper")
    r = f.renderer
    counts = np.zeros((h, w, 2), np.int32)
    n = 0
    for ev in r.stream(int((t0 + window) * 1e6)):
        e = ev[ev["t"] >= t0 * 1e6]
        n += len(e)
        np.add.at(counts, (e["y"], e["x"], e["p"]), 1)
    a_on, a_off = np.clip(counts[..., 1] / 2.0, 0, 1), np.clip(counts[..., 0] / 2.0, 0, 1)
    img = np.ones((h, w, 3))
    img[..., 0] -= a_on
    img[..., 1] -= np.maximum(a_on, a_off)
    img[..., 2] -= a_off
    t = np.array([t0 + window / 2])
    R_wc, o_wc = r.camera_pose(t)
    R_wb, p_wb = r.target_pose(t)
    hubs = np.asarray(f.params.motor_positions, float).copy()
    hubs[:, 2] = f.params.geometry.rotor_z
    uv, _ = project(r.cam, (hubs @ R_wb[0].T + p_wb[0] - o_wc[0]) @ R_wc[0])
    c, _ = project(r.cam, ((p_wb[0] - o_wc[0]) @ R_wc[0])[None])
    rpm = f.trajectory.rpm[int(t[0] / f.trajectory.dt_s)]
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(np.clip(img, 0, 1))
    ax.set_axis_off()
    for i in range(4):
        d = uv[i] - c[0]
        q = uv[i] + 1.1 * d
        ax.text(q[0], q[1], f"motor {i + 1}\n{rpm[i]:.0f} RPM", fontsize=10, ha="left" if d[0] > 0 else "right",
                va="bottom" if d[1] < 0 else "top")
    ax.plot(c[0, 0], c[0, 1], "g+", ms=14, mew=2)
    ax.text(10, 25, f"{scenario}, t = {t0:.2f}-{t0 + window:.2f} s ({window * 1e3:.0f} ms), {n:,} events, "
            f"{w}x{h}, noise 'paper'", fontsize=12)
    fig.savefig(path)
    print(f"frame: {path} ({n:,} events in {window * 1e3:.0f} ms)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="validation", help="scenario of the throughput run (default: validation)")
    ap.add_argument("--duration", type=float, nargs="+", default=[20.0, 60.0],
                    help="throughput run length(s) [s], each in a fresh process (default: 20 60; 0 skips)")
    ap.add_argument("--rates-duration", type=float, default=3.0,
                    help="seconds of each scenario for the rate table (default: 3; 0 skips)")
    ap.add_argument("--resolution", default="1280x720", help="WxH (default: 1280x720)")
    ap.add_argument("--noise", default="paper", help="noise level (default: paper)")
    ap.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    ap.add_argument("--frame", default=None, help="write a 10 ms event frame (PNG) of --frame-scenario at --frame-time")
    ap.add_argument("--frame-scenario", default="validation", help="scenario of the frame (default: validation)")
    ap.add_argument("--frame-time", type=float, default=6.0, help="start of the frame's 10 ms window [s] (default: 6)")
    a = ap.parse_args()
    w, h = (int(v) for v in a.resolution.lower().split("x"))
    durations = [d for d in a.duration if d > 0]
    if durations:
        throughput(a.scenario, durations, (w, h), a.noise, a.seed)
    if a.rates_duration > 0:
        rates(a.rates_duration, (w, h), a.noise, a.seed)
    if a.frame:
        frame_png(a.frame, a.frame_scenario, a.frame_time, resolution=(w, h))
    return 0


if __name__ == "__main__":
    sys.exit(main())
