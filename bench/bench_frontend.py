"""Frontend speed and memory, with baselines measured in the same run.

1. Whole events -> RPM frontend (CC detector; filter, frames, detection, tracking, RPM, not
   the geometry Measurer) on a simulated flight log: million events per second of CPU time of
   the processing thread (one core; reading the file excluded: chunks are decoded first) and
   of wall time, CPU per stage, the ratio to real time, and ratios to two baselines measured
   in the same run, alternated with it (np.sort of the same chunks' x coordinates, and the
   STC filter alone).
2. The STC filter (and our background-activity variant) side by side with dv-processing's
   ``BackgroundActivityNoiseFilter`` (C++) on the same events, 10 ms batches, 2 ms window.
   Events reach dv-processing through its AEDAT4 reader (written by faery); only the
   filter calls (``accept`` + ``generateEvents``) are timed.
3. Peak RSS of ``propsense frontend`` on the same scenario simulated at two lengths.

    .venv/bin/python bench/bench_frontend.py [--log LOG_DIR] [--seconds S] [--duration 4] [--skip-rss]
    .venv/bin/python bench/bench_frontend.py --log LOG_DIR --seconds 3 --compare-with OLD_TREE [--pairs 5]   # before/after

Without ``--log`` the script simulates the ``validation`` scenario into a temporary directory
with ``propsense simulate``. The machine is shared: read ratios, not absolute numbers.
"""

from __future__ import annotations

import argparse
import datetime
import inspect
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROPSENSE = [sys.executable, "-m", "propsense"]


def simulate(out: Path, duration_s: float, scenario: str = "validation", seed: int = 1) -> Path:
    cmd = PROPSENSE + ["simulate", str(out), "--scenario", scenario, "--duration", str(duration_s), "--seed", str(seed)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out


def load_chunks(log_dir: Path, max_s: float | None = None):
    from propsense.flightlog import FlightLog

    log = FlightLog(log_dir)
    chunks = []
    for c in log.iter_chunks():
        chunks.append(c)
        if max_s is not None and (c.t_end_us - chunks[0].t_start_us) * 1e-6 >= max_s:
            break
    return log, chunks


def _frontend_run(log, chunks, detector: str, params: dict):
    from frontend import Frontend, FrontendConfig

    fe = Frontend(log.meta.camera, log.meta.vehicle, FrontendConfig(detector=detector, **params))
    t0, c0 = time.perf_counter(), time.thread_time()
    for c in chunks:
        fe.process(c)
    fe.finish()
    return time.perf_counter() - t0, time.thread_time() - c0, fe


def _baseline_run(chunks):
    """CPU seconds of the same-run baselines: ``np.sort`` of every chunk's x coordinates, and our
    STC filter alone over the same chunks (a fresh state)."""
    from frontend.noise_filter import NoiseFilter

    c0 = time.thread_time()
    for c in chunks:
        np.sort(c.events["x"])
    sort_s = time.thread_time() - c0
    w = int(max(c.events["x"].max() for c in chunks if len(c))) + 1
    h = int(max(c.events["y"].max() for c in chunks if len(c))) + 1
    f = NoiseFilter(w, h, "stc", 2000)
    lean = "want_mask" in inspect.signature(f.filter).parameters  # not in trees before the single pass
    c0 = time.thread_time()
    for c in chunks:
        f.filter(c.events, want_mask=False) if lean else f.filter(c.events)
    return sort_s, time.thread_time() - c0


def bench_frontend(log, chunks, repeats: int = 3, detector: str = "cc", **params) -> dict:
    """Events -> per-propeller RPM (filter, frames, detection, tracking, RPM; the geometry
    Measurer of frontend/measure.py is not part of it, see bench_measure.py). Best of
    ``repeats`` runs alternated with the baselines, each the least CPU time seen."""
    n = sum(len(c) for c in chunks)
    span_s = (chunks[-1].t_end_us - chunks[0].t_start_us) * 1e-6
    _frontend_run(log, chunks[:20], detector, params)  # warm-up: numba cache, first-call paths
    _baseline_run(chunks[:20])
    best = None
    sort_s = stc_s = np.inf
    for _ in range(repeats):
        wall, cpu, fe = _frontend_run(log, chunks, detector, params)
        if best is None or cpu < best[1]:
            best = (wall, cpu, dict(getattr(fe, "cpu_timings_s", fe.timings_s)), fe.n_chunks)
        a, b = _baseline_run(chunks)
        sort_s, stc_s = min(sort_s, a), min(stc_s, b)
    wall, cpu, stages, n_chunks = best
    return {"events": n, "span_s": span_s, "log_mev_per_s": n / span_s / 1e6, "wall_s": wall, "cpu_s": cpu,
            "mev_per_s": n / cpu / 1e6, "wall_mev_per_s": n / wall / 1e6, "x_realtime": span_s / cpu,
            "stages_s": stages, "n_chunks": n_chunks, "events_per_chunk": n / n_chunks,
            "sort_mev_per_s": n / sort_s / 1e6, "stc_mev_per_s": n / stc_s / 1e6}


def print_frontend(label: str, r: dict, ref: dict | None = None) -> None:
    per_chunk = r["cpu_s"] / r["n_chunks"] * 1e3
    rel = f"; {r['mev_per_s'] / ref['mev_per_s']:.2f}x the default" if ref else ""
    print(f"{label}: {r['mev_per_s']:.1f} Mev/s of CPU time on one core ({r['wall_mev_per_s']:.1f} Mev/s wall), "
          f"{per_chunk:.2f} ms CPU per chunk of {r['events_per_chunk'] / 1e3:.0f} k events{rel}")
    print(f"  same-run baselines: np.sort of the chunks' x {r['sort_mev_per_s']:.1f} Mev/s, STC filter alone "
          f"{r['stc_mev_per_s']:.1f} Mev/s -> frontend / sort = {r['mev_per_s'] / r['sort_mev_per_s']:.3f}, "
          f"frontend / STC alone = {r['mev_per_s'] / r['stc_mev_per_s']:.3f}")


def bench_filters(log, chunks, max_events: int = 5_000_000, window_us: int = 2000) -> dict:
    from frontend.noise_filter import NoiseFilter

    ev = np.concatenate([c.events for c in chunks])[:max_events]
    t_end = int(ev["t"][-1]) + 1
    edges = np.arange(int(ev["t"][0]) // 10_000 * 10_000, t_end + 10_000, 10_000)
    cuts = np.searchsorted(ev["t"], edges)
    batches = [ev[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
    w, h = log.meta.camera.width, log.meta.camera.height
    out = {"events": len(ev)}
    kept = {}
    for mode in ("stc", "baf"):
        f = NoiseFilter(w, h, mode, window_us)
        f.keep_mask(batches[0][:1000])  # compile / load the cache outside the timing
        best = np.inf
        for _ in range(3):
            f = NoiseFilter(w, h, mode, window_us)
            t0 = time.perf_counter()
            for b in batches:
                f.keep_mask(b)
            best = min(best, time.perf_counter() - t0)
        out[f"propsense_{mode}_mev_per_s"] = len(ev) / best / 1e6
        kept[mode] = f.n_kept
    try:
        import dv_processing as dv
        import faery
    except ImportError as exc:
        out["dv_error"] = f"dv-processing not installed ({exc}); pip install -e '.[bench]'"
        return out
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "events.aedat4"
        fe_ev = np.zeros(len(ev), dtype=faery.EVENTS_DTYPE)
        fe_ev["t"], fe_ev["x"], fe_ev["y"], fe_ev["on"] = ev["t"] - ev["t"][0], ev["x"], ev["y"], ev["p"] == 1
        faery.events_stream_from_array(fe_ev, (w, h)).to_file(path)
        rec = dv.io.MonoCameraRecording(str(path))
        stores = []
        while True:
            s = rec.getNextEventBatch()
            if s is None:
                break
            stores.append(s)
        n_dv = sum(s.size() for s in stores)
        store = dv.EventStore()
        for s in stores:
            store.add(s)
        t0_dv = store.getLowestTime()
        dv_batches = [store.sliceTime(t0_dv + int(a - edges[0]), t0_dv + int(b - edges[0]))
                      for a, b in zip(edges[:-1], edges[1:])]
    best = np.inf
    for _ in range(3):
        filt = dv.noise.BackgroundActivityNoiseFilter((w, h), backgroundActivityDuration=datetime.timedelta(microseconds=window_us))
        n_out = 0
        t0 = time.perf_counter()
        for b in dv_batches:
            filt.accept(b)
            n_out += filt.generateEvents().size()
        best = min(best, time.perf_counter() - t0)
    out["dv_baf_mev_per_s"] = n_dv / best / 1e6
    out["dv_events"] = n_dv
    out["kept_fraction"] = {"propsense_stc": kept["stc"] / len(ev), "propsense_baf": kept["baf"] / len(ev),
                            "dv_baf": n_out / max(n_dv, 1)}
    return out


def _ab_child(log_dir: Path, seconds: float | None) -> int:
    """One measurement of the default CC frontend with whatever ``frontend`` package is first on
    the path (see ``--compare-with``), printed as one JSON line."""
    import json

    import frontend

    log, chunks = load_chunks(log_dir, seconds)
    r = bench_frontend(log, chunks, repeats=3)
    print(json.dumps({"tree": str(Path(frontend.__file__).parents[1]), "mev_per_s": r["mev_per_s"],
                      "wall_mev_per_s": r["wall_mev_per_s"], "ms_per_chunk": r["cpu_s"] / r["n_chunks"] * 1e3,
                      "sort_mev_per_s": r["sort_mev_per_s"], "stc_mev_per_s": r["stc_mev_per_s"]}))
    return 0


def compare_trees(log_dir: Path, seconds: float | None, other: Path, pairs: int = 2) -> None:
    """Before/after: the default CC frontend of ``other`` (a source tree holding ``frontend/`` and
    ``propsense/``, e.g. ``git archive OLD frontend propsense | tar -x -C DIR``) and of this
    checkout, measured in alternated child processes on the same chunks."""
    import json
    import os

    ratios, sort_ratios = [], []
    for _ in range(pairs):
        pair = []
        for tree in (other, ROOT):
            env = dict(os.environ, PYTHONPATH=str(tree))
            cmd = [sys.executable, str(Path(__file__).resolve()), "--log", str(log_dir), "--ab-child"]
            if seconds is not None:
                cmd += ["--seconds", str(seconds)]
            out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            pair.append(r)
            print(f"  {r['tree']}: {r['mev_per_s']:.2f} Mev/s CPU ({r['wall_mev_per_s']:.2f} wall), "
                  f"{r['ms_per_chunk']:.2f} ms/chunk; / np.sort {r['mev_per_s'] / r['sort_mev_per_s']:.3f}, "
                  f"/ STC alone {r['mev_per_s'] / r['stc_mev_per_s']:.3f}")
        old, new = pair
        ratios.append(new["mev_per_s"] / old["mev_per_s"])
        sort_ratios.append((new["mev_per_s"] / new["sort_mev_per_s"]) / (old["mev_per_s"] / old["sort_mev_per_s"]))
    print(f"  this checkout / {other}: Mev/s ratio per pair {', '.join(f'{x:.2f}' for x in ratios)} "
          f"(median {np.median(ratios):.2f}); of the ratios to np.sort {', '.join(f'{x:.2f}' for x in sort_ratios)} "
          f"(median {np.median(sort_ratios):.2f})")


def peak_rss_mb(log_dir: Path) -> float:
    """Peak resident memory of `propsense frontend` on ``log_dir``, polled every 20 ms.

    (Not ``wait4``'s ru_maxrss: a forked child inherits the parent's high-water mark, and this
    parent holds a whole log's events in memory.)
    """
    import psutil

    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(PROPSENSE + ["frontend", str(log_dir), "--out", tmp, "--quiet", "--no-measurements"],
                                stdout=subprocess.DEVNULL)
        ps = psutil.Process(proc.pid)
        peak = 0
        while proc.poll() is None:
            try:
                peak = max(peak, ps.memory_info().rss)
            except psutil.NoSuchProcess:
                break
            time.sleep(0.02)
        if proc.returncode != 0:
            raise RuntimeError(f"propsense frontend failed on {log_dir}")
    return peak / 2**20


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="flight log to benchmark on (default: simulate 'validation')")
    ap.add_argument("--duration", type=float, default=4.0, help="simulated length [s] (default: 4)")
    ap.add_argument("--seconds", type=float, default=None, help="benchmark the first S seconds of the log only "
                    "(the chunks are held in memory; default: the whole log)")
    ap.add_argument("--compare-with", type=Path, metavar="TREE",
                    help="only compare the default CC frontend of this source tree (holding frontend/ and "
                         "propsense/, e.g. from git archive) with this checkout's, alternated child processes")
    ap.add_argument("--pairs", type=int, default=2, help="alternated (old, this) child-process pairs of "
                    "--compare-with (default: 2)")
    ap.add_argument("--ab-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--skip-rss", action="store_true", help="skip the peak-RSS runs (two more simulations)")
    ap.add_argument("--rss-logs", nargs=2, type=Path, metavar=("SHORT", "LONG"),
                    help="measure peak RSS on these two logs instead of simulating two lengths")
    args = ap.parse_args(argv)
    if args.ab_child:
        return _ab_child(args.log, args.seconds)
    if args.compare_with:
        if not args.log:
            ap.error("--compare-with needs --log")
        print(f"default CC frontend, {args.compare_with} vs {ROOT}, alternated:")
        compare_trees(args.log, args.seconds, args.compare_with, args.pairs)
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="propsense-bench-fe-"))
    try:
        log_dir = args.log or simulate(tmp / "validation", args.duration)
        log, chunks = load_chunks(log_dir, args.seconds)
        r = bench_frontend(log, chunks)
        print(f"log: {log_dir}  {r['events']} events over {r['span_s']:.2f} s ({r['log_mev_per_s']:.2f} Mev/s of flight)")
        print("whole frontend = events -> per-propeller RPM (filter, frames, detection, tracking, RPM); "
              "the geometry Measurer (issue 5) is not included: bench/bench_measure.py")
        print_frontend("whole frontend (CC, defaults)", r)
        print(f"  = {r['x_realtime']:.1f}x real time (target >= 20 Mev/s)")
        total = sum(r["stages_s"].values())
        print("  CPU per stage [ms/chunk]: " + ", ".join(
            f"{k} {v / r['n_chunks'] * 1e3:.2f} ({v / total * 100:.0f}%)" for k, v in r["stages_s"].items())
            + "  (filter = the one pass over the events: noise filter + frame counts or re-detection sums;"
              " frames = preparing them)")
        r_every = bench_frontend(log, chunks, repeats=2, rpm_every=2)
        print_frontend("  with spectra and rpm.csv rows every 2nd chunk (rpm_every=2, 50 Hz rows)", r_every, r)
        r0 = bench_frontend(log, chunks, repeats=1, cc_redetect_every=0)
        print_frontend("  CC on every chunk (cc_redetect_every=0)", r0, r)
        r3 = bench_frontend(log, chunks, repeats=1, cc_full_frame_every=0)
        print_frontend("  CC on the whole frame at every full detection (cc_full_frame_every=0, the default before)", r3, r)
        # HDBSCAN on every chunk costs ~0.1 s per chunk here: time it on the first 2 s only.
        head = [c for c in chunks if c.t_end_us - chunks[0].t_start_us <= 2_000_000]
        h10 = bench_frontend(log, head, repeats=1, detector="hdbscan")
        h1 = bench_frontend(log, head, repeats=1, detector="hdbscan", hdbscan_full_every=1)
        from frontend import FrontendConfig

        print(f"whole frontend (HDBSCAN), first 2 s: {h10['mev_per_s']:.2f} Mev/s with HDBSCAN every "
              f"{FrontendConfig().hdbscan_full_every}th chunk and re-detection between (default), {h1['mev_per_s']:.2f} Mev/s with HDBSCAN on every chunk "
              f"(hdbscan_full_every=1): {h10['mev_per_s'] / h1['mev_per_s']:.1f}x")
        f = bench_filters(log, chunks)
        print(f"noise filters on the same {f['events']} events (10 ms batches, 2 ms window):")
        print(f"  propsense STC {f['propsense_stc_mev_per_s']:.1f} Mev/s, propsense BAF {f['propsense_baf_mev_per_s']:.1f} Mev/s")
        if "dv_baf_mev_per_s" in f:
            print(f"  dv-processing BackgroundActivityNoiseFilter {f['dv_baf_mev_per_s']:.1f} Mev/s ({f['dv_events']} events)")
            print(f"  ratio STC / dv BAF = {f['propsense_stc_mev_per_s'] / f['dv_baf_mev_per_s']:.2f}, "
                  f"BAF / dv BAF = {f['propsense_baf_mev_per_s'] / f['dv_baf_mev_per_s']:.2f}")
            print(f"  whole frontend (CC) / dv BAF alone = {r['mev_per_s'] / f['dv_baf_mev_per_s']:.2f} (CC on every chunk: "
                  f"{r0['mev_per_s'] / f['dv_baf_mev_per_s']:.2f}; HDBSCAN default: {h10['mev_per_s'] / f['dv_baf_mev_per_s']:.3f}; "
                  f"rpm_every=2: {r_every['mev_per_s'] / f['dv_baf_mev_per_s']:.2f}) "
                  "(findings.md measured dv BAF at 29-36 Mev/s on an idle core of this machine type)")
            kf = f["kept_fraction"]
            print(f"  kept: STC {kf['propsense_stc']:.3f}, BAF {kf['propsense_baf']:.3f}, dv BAF {kf['dv_baf']:.3f}")
        else:
            print("  " + f["dv_error"])
        if args.rss_logs:
            from propsense.flightlog import FlightLog

            (a_dir, b_dir) = args.rss_logs
            spans = []
            for d in (a_dir, b_dir):
                obs = FlightLog(d).observer()
                spans.append(float(obs.t_s[-1] - obs.t_s[0]))
            a, b = peak_rss_mb(a_dir), peak_rss_mb(b_dir)
            print(f"peak RSS of `propsense frontend`: {a:.0f} MB on {a_dir.name} ({spans[0]:.0f} s), {b:.0f} MB on "
                  f"{b_dir.name} ({spans[1]:.0f} s): ratio {b / a:.2f} for {spans[1] / spans[0]:.1f}x the length")
        elif not args.skip_rss:
            short = log_dir if args.log else simulate(tmp / "short", args.duration)
            long_ = simulate(tmp / "long", 2 * args.duration) if not args.log else None
            if long_ is None:
                print("peak RSS: pass no --log to compare two simulated lengths")
            else:
                a, b = peak_rss_mb(short), peak_rss_mb(long_)
                print(f"peak RSS of `propsense frontend`: {a:.0f} MB at {args.duration:g} s, {b:.0f} MB at "
                      f"{2 * args.duration:g} s (ratio {b / a:.2f}; bounded memory means ~1)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
