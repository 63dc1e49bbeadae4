"""Every writer round-trips exactly; our decoders agree with independent encoders/decoders."""

from __future__ import annotations

import numpy as np
import pytest

from propsense.events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from propsense.io import WRITER_FORMATS, open_events, open_writer, summarize

SENSOR = SensorSize(1280, 720)
EXT = {"evt3": "raw", "hdf5": "h5", "npz": "npz", "csv": "csv"}


def synthetic(n=200_000, span_us=60_000_000, seed=0, n_trig=40):
    """Sorted events over ``span_us`` (several EVT3 24-bit timer wraps, 2^24 µs = 16.8 s),
    with bursts sharing one timestamp and a long silent gap, plus triggers."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, span_us, n))
    t[1000:1400] = t[1000]  # many events on one microsecond
    gap = n // 2
    t[gap:] += 40_000_000  # a 40 s gap with no event at all: TIME_HIGH must bridge it
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = t
    ev["x"] = rng.integers(0, SENSOR.width, n)
    ev["y"] = rng.integers(0, SENSOR.height, n)
    ev["p"] = rng.integers(0, 2, n)
    tr = np.empty(n_trig, TRIGGER_DTYPE)
    tr["t"] = np.sort(rng.integers(0, int(t[-1]), n_trig))
    tr["id"] = rng.integers(0, 4, n_trig)
    tr["p"] = np.arange(n_trig) % 2
    return ev, tr


def write_in_chunks(path, fmt, ev, tr, chunk_us=1_000_000, sensor=SENSOR):
    """Write consecutive time windows, as the simulator does."""
    edges = np.arange(0, int(max(ev["t"][-1], tr["t"][-1] if len(tr) else 0)) + chunk_us + 1, chunk_us)
    ie = np.searchsorted(ev["t"], edges)
    it = np.searchsorted(tr["t"], edges)
    with open_writer(path, fmt, sensor) as w:
        for k in range(len(edges) - 1):
            w.write(ev[ie[k]: ie[k + 1]], tr[it[k]: it[k + 1]] if len(tr) else None)


def read_all(path, **kw):
    src = open_events(path, **kw)
    parts = list(src.batches())
    return src, np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


@pytest.mark.parametrize("fmt", WRITER_FORMATS)
def test_writer_round_trip_is_exact(tmp_path, fmt):
    ev, tr = synthetic()
    if fmt == "csv":
        ev, tr = ev[:20_000], tr[:0]  # CSV carries no triggers; keep the text file small
    path = tmp_path / f"rt.{EXT[fmt]}"
    write_in_chunks(path, fmt, ev, tr)
    src, ev2, tr2 = read_all(path)
    assert src.format == fmt and src.sensor == SENSOR
    np.testing.assert_array_equal(ev2, ev)
    np.testing.assert_array_equal(tr2, tr)


def test_evt3_writer_output_decodes_identically_in_evt3_package_and_faery(tmp_path):
    ev, tr = synthetic(n=100_000)
    path = tmp_path / "x.raw"
    write_in_chunks(path, "evt3", ev, tr)
    evt3 = pytest.importorskip("evt3", reason="the evt3 package (test extra) is not installed")
    ref, ref_tr = evt3.decode_file_with_triggers(str(path))
    np.testing.assert_array_equal(ref.timestamp.astype(np.int64), ev["t"])
    np.testing.assert_array_equal(ref.x, ev["x"])
    np.testing.assert_array_equal(ref.y, ev["y"])
    np.testing.assert_array_equal(ref.polarity, ev["p"])
    np.testing.assert_array_equal(ref_tr.timestamp.astype(np.int64), tr["t"])
    np.testing.assert_array_equal(ref_tr.id, tr["id"])
    np.testing.assert_array_equal(ref_tr.value, tr["p"])
    from faery.extension import evt

    with evt.Decoder(path, None, None) as d:
        assert tuple(d.dimensions) == (SENSOR.width, SENSOR.height)  # faery reads our header
        packets = list(d)
    fe = np.concatenate([p["events"] for p in packets if "events" in p])
    np.testing.assert_array_equal(fe["t"].astype(np.int64), ev["t"])  # monotone data: no clamping
    np.testing.assert_array_equal(fe["x"], ev["x"])


def test_evt3_writer_streams_in_bounded_memory(tmp_path):
    """Many small writes: the file grows, nothing accumulates in the writer."""
    ev, _ = synthetic(n=50_000, n_trig=0)
    path = tmp_path / "s.raw"
    with open_writer(path, "evt3", SENSOR) as w:
        for a in range(0, len(ev), 1000):
            w.write(ev[a: a + 1000])
        assert not any(isinstance(v, np.ndarray) and v.nbytes > 1 << 16 for v in vars(w).values())
    assert summarize(path).events == len(ev)


def test_evt2_decoder_matches_faery_encoder(tmp_path):
    from faery.extension import evt

    ev, _ = synthetic(n=50_000, span_us=3_000_000, n_trig=0)
    packet = np.zeros(len(ev), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    packet["t"], packet["x"], packet["y"], packet["on"] = ev["t"], ev["x"], ev["y"], ev["p"]
    path = tmp_path / "evt2.raw"
    with evt.Encoder(path, "evt2", False, (SENSOR.width, SENSOR.height), True) as enc:
        enc.write({"events": packet})
    src, ev2, _ = read_all(path)
    assert src.format == "evt2" and src.sensor == SENSOR
    np.testing.assert_array_equal(ev2, ev)


def _evt21_words(ev, tr):
    """EVT 2.1 words built from Prophesee's published layout (faery has no EVT 2.1 encoder):
    bits 63-60 type, 59-54 time low, 53-43 x (vector base), 42-32 y, 31-0 validity mask;
    TIME_HIGH 0x8 with t >> 6 in bits 59-32; EXT_TRIGGER 0xA with id in bits 44-40, edge bit 32."""
    words = []
    last_th = None
    items = sorted([(int(e["t"]), 1, i) for i, e in enumerate(ev)] + [(int(r["t"]), 0, i) for i, r in enumerate(tr)])
    k = 0
    while k < len(items):
        t, kind, i = items[k]
        if t >> 6 != last_th:
            last_th = t >> 6
            words.append((0x8 << 60) | (last_th << 32))
        if kind == 0:
            r = tr[i]
            words.append((0xA << 60) | ((t & 63) << 54) | (int(r["id"]) << 40) | (int(r["p"]) << 32))
            k += 1
            continue
        e = ev[i]
        base = int(e["x"]) & ~31
        mask = 0
        # Gather the following events on the same time, row, polarity and 32-column group.
        while k < len(items) and items[k][1] == 1 and items[k][0] == t:
            f = ev[items[k][2]]
            if (int(f["y"]), int(f["p"]), int(f["x"]) & ~31) != (int(e["y"]), int(e["p"]), base) or (mask >> (int(f["x"]) - base)) & 1:
                break
            mask |= 1 << (int(f["x"]) - base)
            k += 1
        words.append((int(e["p"]) << 60) | ((t & 63) << 54) | (base << 43) | (int(e["y"]) << 32) | mask)
    return np.array(words, dtype="<u8")


@pytest.mark.parametrize("legacy", [False, True])
def test_evt21_decoder_matches_the_published_layout(tmp_path, legacy):
    rng = np.random.default_rng(3)
    n = 3000
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 300, n)) * 97  # ~10 events per microsecond, times beyond 2^6
    ev["y"] = rng.integers(0, 4, n)  # few rows and columns: many events share a vector word
    ev["x"] = rng.integers(0, 96, n)
    ev["p"] = rng.integers(0, 2, n)
    order = np.lexsort((ev["x"], ev["p"], ev["y"], ev["t"]))  # vector words list columns in order
    ev = ev[order]
    _, first = np.unique(np.stack([ev["t"], ev["x"], ev["y"]]), axis=1, return_index=True)
    ev = ev[np.sort(first)]  # one event per pixel and microsecond
    tr = np.array([(100, 2, 1), (20_000, 2, 0)], TRIGGER_DTYPE)
    words = _evt21_words(ev, tr)
    if legacy:
        words = np.ascontiguousarray(words.view("<u4").reshape(-1, 2)[:, ::-1]).view("<u8").ravel()
    fmt_line = "EVT21;height=720;width=1280" + (";endianness=legacy" if legacy else "")
    path = tmp_path / "e21.raw"
    path.write_bytes(f"% evt 2.1\n% format {fmt_line}\n% end\n".encode() + words.tobytes())
    src, ev2, tr2 = read_all(path)
    assert src.format == "evt21" and src.sensor == SENSOR
    assert len(words) < len(ev)  # vectors were used
    np.testing.assert_array_equal(ev2, ev)
    np.testing.assert_array_equal(tr2, tr)


def test_dat_decoder_matches_faery_encoder(tmp_path):
    from faery.extension import dat

    ev, _ = synthetic(n=30_000, span_us=5_000_000, n_trig=0)
    packet = np.zeros(len(ev), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
    packet["t"], packet["x"], packet["y"], packet["payload"] = ev["t"], ev["x"], ev["y"], ev["p"]
    path = tmp_path / "x.dat"
    with dat.Encoder(path, "dat2", "cd", False, (SENSOR.width, SENSOR.height)) as enc:
        enc.write(packet)
    src, ev2, _ = read_all(path)
    assert src.format == "dat" and src.sensor == SENSOR
    np.testing.assert_array_equal(ev2, ev)


def test_dat_32bit_timer_wrap_is_unwrapped(tmp_path):
    t = np.array([10, 4_294_967_000, 200, 300], np.int64)  # wraps after the second event
    words = np.zeros((4, 2), "<u4")
    words[:, 0] = t
    words[:, 1] = 5 | (6 << 14) | (1 << 28)
    path = tmp_path / "w.dat"
    path.write_bytes(b"% Version 2\n% Width 640\n% Height 480\n" + bytes([0x0C, 8]) + words.tobytes())
    _, ev, _ = read_all(path)
    np.testing.assert_array_equal(ev["t"], [10, 4_294_967_000, 2**32 + 200, 2**32 + 300])
    assert (ev["x"] == 5).all() and (ev["y"] == 6).all() and (ev["p"] == 1).all()


def test_aedat4_triggers_are_kept_apart(tmp_path):
    dv = pytest.importorskip("dv_processing", reason="dv-processing (bench extra) is not installed")
    path = tmp_path / "t.aedat4"
    cfg = dv.io.MonoCameraWriter.Config("test")
    cfg.addEventStream((64, 48))
    cfg.addTriggerStream()
    writer = dv.io.MonoCameraWriter(str(path), cfg)
    store = dv.EventStore()
    for i in range(10):
        store.push_back(1000 + 10 * i, i, i, bool(i % 2))
    writer.writeEvents(store)
    writer.writeTrigger(dv.Trigger(1005, dv.TriggerType.EXTERNAL_SIGNAL_RISING_EDGE))
    writer.writeTrigger(dv.Trigger(1015, dv.TriggerType.EXTERNAL_SIGNAL_FALLING_EDGE))
    writer.writeTrigger(dv.Trigger(1020, dv.TriggerType.APS_FRAME_START))  # not an external trigger
    del writer
    src, ev, tr = read_all(path)
    assert src.sensor == SensorSize(64, 48)
    assert len(ev) == 10 and list(ev["t"]) == [1000 + 10 * i for i in range(10)]
    assert tr.tolist() == [(1005, 0, 1), (1015, 0, 0)]


def test_npy_structured_and_column_arrays(tmp_path):
    ev, _ = synthetic(n=5000, n_trig=0)
    np.save(tmp_path / "s.npy", ev)
    np.save(tmp_path / "c.npy", np.stack([ev[k].astype(np.int64) for k in ("t", "x", "y", "p")], axis=1))
    for name in ("s.npy", "c.npy"):
        _, ev2, _ = read_all(tmp_path / name, sensor=SENSOR)
        np.testing.assert_array_equal(ev2, ev)


@pytest.mark.parametrize("fmt", ["evt3", "hdf5", "npz", "csv", "dat"])
def test_batches_stay_within_the_batch_bound(tmp_path, monkeypatch, fmt):
    """Whatever the file size, no batch exceeds BATCH_EVENTS (shrunk here to 1000)."""
    import importlib

    ev, _ = synthetic(n=20_000, n_trig=0)
    path = tmp_path / f"b.{EXT.get(fmt, fmt)}"
    if fmt == "dat":
        from faery.extension import dat

        packet = np.zeros(len(ev), [("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("payload", "u1")])
        packet["t"], packet["x"], packet["y"], packet["payload"] = ev["t"], ev["x"], ev["y"], ev["p"]
        with dat.Encoder(path, "dat2", "cd", False, (SENSOR.width, SENSOR.height)) as enc:
            enc.write(packet)
    else:
        write_in_chunks(path, fmt, ev, np.zeros(0, TRIGGER_DTYPE))
    module = {"evt3": "raw", "hdf5": "hdf5", "npz": "numpy_files", "csv": "text", "dat": "dat"}[fmt]
    mod = importlib.import_module(f"propsense.io.{module}")
    monkeypatch.setattr(mod, "BATCH_EVENTS", 1000)
    if fmt == "csv":
        monkeypatch.setattr(mod, "_CSV_BLOCK", 1000)
    sizes = [len(e) for e, _ in open_events(path).batches()]
    assert sum(sizes) == len(ev) and max(sizes) <= 1000 and len(sizes) >= 20
