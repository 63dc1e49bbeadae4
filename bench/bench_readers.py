"""Reader and writer throughput of propsense.io, per format, against baselines measured in
the same run (the machine is shared: absolute figures are noisy, ratios much less so).

For each format a synthetic recording (default 10 M events, 1280x720, 10 s, with bursts
sharing a timestamp) is written, through our writers where we have one, else through faery
(EVT 2.0, DAT, AEDAT 4, and CSV, whose faery flavour both libraries read); the ROS 2 bag
carries the EVT 3.0 file's words as EventPacket messages of 64 KiB. Then:

- ``ours``: ``open_events(path).batches()`` to the end (decoding, order and range checks);
- ``np.fromfile``: reading the same file's bytes into memory (the I/O + memory floor);
- ``faery`` / ``evt3``: the same file decoded by those libraries, where they read it;
- ``peak MB``: the most memory allocated at once while streaming the whole file (tracemalloc,
  an untimed pass): bounded by the batch size, not the file size.

Writers: our EVT3 / HDF5 / NPZ writers fed 1 M-event chunks, against ``ndarray.tofile`` of the
same events (EVENT_DTYPE, 16 bytes each) as baseline. Real files: ours on every recording in
../shared/data/real (small files: per-call overheads dominate).

Run: ``.venv/bin/python bench/bench_readers.py [--events 10000000] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from propsense.events import EVENT_DTYPE, SensorSize
from propsense.io import open_events, open_writer

SENSOR = SensorSize(1280, 720)
ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


def synthetic(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ev = np.empty(n, EVENT_DTYPE)
    # ~1 event per µs on average, in bursts: a propeller-like scene repeats rows and times.
    ev["t"] = np.sort(rng.integers(0, n, n))
    ev["x"] = rng.integers(0, SENSOR.width, n)
    ev["y"] = rng.integers(0, SENSOR.height, n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


def best_of(repeat: int, fn) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def read_ours(path, **kw) -> int:
    return sum(len(e) for e, _ in open_events(path, **kw).batches())


def read_fromfile(path) -> int:
    if Path(path).is_dir():
        return sum(len(np.fromfile(p, np.uint8)) for p in Path(path).iterdir())
    return len(np.fromfile(path, np.uint8))


def read_faery(path, fmt) -> int:
    import faery
    from faery.extension import aedat, dat, evt

    if fmt in ("evt2", "evt3"):
        with evt.Decoder(path, (SENSOR.width, SENSOR.height), fmt) as d:
            return sum(len(p["events"]) for p in d if "events" in p)
    if fmt == "dat":
        with dat.Decoder(path, (SENSOR.width, SENSOR.height), "dat2") as d:
            return sum(len(p) for p in d)
    if fmt == "aedat4":
        with aedat.Decoder(path) as d:
            return sum(len(p) for tr, p in d if tr.data_type == "events")
    if fmt == "csv":
        return sum(len(p) for p in faery.events_stream_from_file(path, dimensions_fallback=(SENSOR.width, SENSOR.height)))
    raise ValueError(fmt)


def read_evt3_package(path) -> int:
    import evt3

    return sum(len(b.timestamp) for b in evt3.decode_file_batches(str(path)))


def peak_alloc_mb(path) -> float:
    """Peak memory [MB] numpy/Python allocate while streaming ``path`` to the end (tracemalloc
    sees numpy's buffers; a separate, untimed pass)."""
    import tracemalloc

    tracemalloc.start()
    try:
        read_ours(path)
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def write_ours(path, fmt, ev, chunk=1_000_000):
    with open_writer(path, fmt, SENSOR) as w:
        for a in range(0, len(ev), chunk):
            w.write(ev[a: a + chunk])


def write_event_packet_bag(path, raw_evt3: Path, message_bytes: int = 1 << 16):
    """A ROS 2 (sqlite3) bag of event_camera_msgs/EventPacket, encoding evt3, whose payloads
    are the EVT 3.0 words of ``raw_evt3`` cut into messages, as the metavision driver sends."""
    from rosbags.rosbag2 import Writer

    from propsense.io.raw import read_raw_header
    from propsense.io.rosbag import EVENT_PACKET, typestore

    data = np.fromfile(raw_evt3, np.uint8, offset=read_raw_header(raw_evt3).data_offset)
    store = typestore(False)
    packet, header, stamp = (store.types[k] for k in (EVENT_PACKET, "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    with Writer(path, version=8) as w:
        conn = w.add_connection("/event_camera/events", EVENT_PACKET, typestore=store)
        for i, a in enumerate(range(0, len(data), message_bytes)):
            msg = packet(header=header(stamp=stamp(sec=i, nanosec=0), frame_id="cam"), height=SENSOR.height,
                         width=SENSOR.width, seq=i, time_base=0, encoding="evt3", is_bigendian=False,
                         events=data[a: a + message_bytes])
            w.write(conn, i, store.serialize_cdr(msg, EVENT_PACKET))


def write_faery(path, fmt, ev):
    from faery.extension import aedat, dat, evt

    import faery

    packet = np.zeros(len(ev), faery.EVENTS_DTYPE)
    packet["t"], packet["x"], packet["y"], packet["on"] = ev["t"], ev["x"], ev["y"], ev["p"]
    if fmt == "evt2":
        with evt.Encoder(path, "evt2", False, (SENSOR.width, SENSOR.height), True) as enc:
            enc.write({"events": packet})
    elif fmt == "dat":
        p2 = packet.astype([("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
        with dat.Encoder(path, "dat2", "cd", False, (SENSOR.width, SENSOR.height)) as enc:
            enc.write(p2)
    elif fmt in ("aedat4", "csv"):
        faery.events_stream_from_array(packet, dimensions=(SENSOR.width, SENSOR.height)).to_file(
            path, zero_t0=False, on_progress=lambda _: None)
    else:
        raise ValueError(fmt)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--events", type=int, default=10_000_000, help="synthetic events per binary format")
    ap.add_argument("--csv-events", type=int, default=1_000_000, help="synthetic events for the CSV file")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement; the best is kept")
    ap.add_argument("--tmp", default=None, help="scratch directory (default: a fresh temporary one)")
    args = ap.parse_args()

    tmp = Path(args.tmp or tempfile.mkdtemp(prefix="propsense-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    n = args.events
    ev = synthetic(n)
    read_ours(_warm_up(tmp))  # compile / load the numba kernels outside the timings

    print(f"# propsense.io bench: {n / 1e6:.0f} M synthetic events, {SENSOR}, best of {args.repeat}")
    print("\n## writers (Mev/s; baseline: ndarray.tofile of the same EVENT_DTYPE events)")
    t_base, _ = best_of(args.repeat, lambda: ev.tofile(tmp / "base.bin"))
    print(f"{'writer':<8} {'Mev/s':>8} {'tofile Mev/s':>13} {'ratio':>6} {'bytes/event':>12}")
    files = {}
    for fmt, ext in (("evt3", "raw"), ("hdf5", "h5"), ("npz", "npz")):
        path = tmp / f"syn.{ext}"
        t, _ = best_of(args.repeat, lambda: write_ours(path, fmt, ev))
        files[fmt] = path
        print(f"{fmt:<8} {n / t / 1e6:8.1f} {n / t_base / 1e6:13.1f} {t_base / t:6.2f} {path.stat().st_size / n:12.2f}")
    for fmt, ext in (("evt2", "raw"), ("dat", "dat"), ("aedat4", "aedat4")):
        path = tmp / f"syn_{fmt}.{ext}"
        write_faery(path, fmt, ev)
        files[fmt] = path
    write_event_packet_bag(tmp / "syn_bag", files["evt3"])
    files["rosbag"] = tmp / "syn_bag"
    csv_path = tmp / "syn.csv"
    write_faery(csv_path, "csv", ev[: args.csv_events])  # faery's CSV (t,x@W,y@H,on), which both read
    files["csv"] = csv_path

    print("\n## readers on synthetic files (Mev/s; ratios = ours / baseline throughput)")
    print("(peak MB: most memory allocated at once while streaming the whole file, tracemalloc)")
    print(f"{'format':<8} {'events':>9} {'file MB':>8} {'peak MB':>8} {'ours':>7} {'fromfile':>9} {'ours/ff':>8}"
          f" {'faery':>7} {'ours/faery':>11} {'evt3 pkg':>9} {'ours/evt3':>10}")
    for fmt in ("evt3", "evt2", "dat", "aedat4", "hdf5", "npz", "rosbag", "csv"):
        path = files[fmt]
        t_ours, count = best_of(args.repeat, lambda: read_ours(path))
        t_ff, _ = best_of(args.repeat, lambda: read_fromfile(path))
        rss = peak_alloc_mb(path)
        size_mb = (sum(p.stat().st_size for p in path.iterdir()) if path.is_dir() else path.stat().st_size) / 2**20
        row = (f"{fmt:<8} {count:>9} {size_mb:8.0f} {rss:8.0f} {count / t_ours / 1e6:7.1f} {count / t_ff / 1e6:9.1f}"
               f" {t_ff / t_ours:8.2f}")
        if fmt in ("evt3", "evt2", "dat", "aedat4", "csv"):
            t_fa, n_fa = best_of(args.repeat, lambda: read_faery(path, fmt))
            assert n_fa == count, (fmt, n_fa, count)
            row += f" {count / t_fa / 1e6:7.1f} {t_fa / t_ours:11.2f}"
        else:
            row += f" {'-':>7} {'-':>11}"
        if fmt == "evt3":
            try:
                t_e3, n_e3 = best_of(args.repeat, lambda: read_evt3_package(path))
                assert n_e3 == count
                row += f" {count / t_e3 / 1e6:9.1f} {t_e3 / t_ours:10.2f}"
            except ImportError:
                row += "   (evt3 package not installed)"
        print(row)

    if REAL.is_dir():
        print(f"\n## readers on the real recordings in {REAL} (small files: fixed costs dominate)")
        print(f"{'file':<34} {'format':<7} {'events':>8} {'ours Mev/s':>11} {'fromfile Mev/s':>15}")
        for path in sorted(REAL.iterdir()):
            if path.name == "README.md":
                continue
            src = open_events(path)
            t_ours, count = best_of(args.repeat, lambda: read_ours(path))
            t_ff, _ = best_of(args.repeat, lambda: read_fromfile(path))
            print(f"{path.name:<34} {src.format:<7} {count:>8} {count / t_ours / 1e6:11.1f} {count / t_ff / 1e6:15.1f}")
    if not args.tmp:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _warm_up(tmp: Path) -> Path:
    path = tmp / "warm.raw"
    write_ours(path, "evt3", synthetic(1000))
    return path


if __name__ == "__main__":
    raise SystemExit(main())
