"""iter_chunks: back-to-back fixed windows, empty ones included, triggers routed, offsets."""

from __future__ import annotations

import numpy as np

from propsense.events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from propsense.io.chunking import rechunk
from propsense.io import iter_chunks, open_writer

SENSOR = SensorSize(32, 32)


def make(ts):
    ev = np.zeros(len(ts), EVENT_DTYPE)
    ev["t"] = ts
    ev["x"] = np.arange(len(ts)) % 32
    return ev


def trig(ts):
    tr = np.zeros(len(ts), TRIGGER_DTYPE)
    tr["t"] = ts
    return tr


def split(ev, tr, sizes):
    """Batches of the given sizes (as a reader would yield), triggers up to each batch's end."""
    out, a, ti = [], 0, 0
    for s in sizes + [len(ev)]:
        b = min(a + s, len(ev))
        tj = len(tr) if b == len(ev) else int(np.searchsorted(tr["t"], ev["t"][b - 1], side="right"))
        out.append((ev[a:b], tr[ti:tj]))
        a, ti = b, tj
        if b == len(ev):
            break
    return out


def test_windows_are_back_to_back_with_empty_ones_and_triggers():
    ev = make([1_000, 1_500, 9_999, 10_000, 45_000, 45_001])
    tr = trig([2_000, 31_000])
    chunks = list(rechunk(split(ev, tr, [1, 2, 1]), 10_000))
    assert [(c.t_start_us, c.t_end_us) for c in chunks] == [(0, 10_000), (10_000, 20_000), (20_000, 30_000),
                                                            (30_000, 40_000), (40_000, 50_000)]
    assert [len(c) for c in chunks] == [3, 1, 0, 0, 2]
    assert [len(c.triggers) for c in chunks] == [1, 0, 0, 1, 0]
    assert chunks[3].triggers["t"][0] == 31_000


def test_batch_boundaries_do_not_change_the_chunks():
    rng = np.random.default_rng(1)
    ev = make(np.sort(rng.integers(0, 1_000_000, 5000)))
    tr = trig(np.sort(rng.integers(0, 1_000_000, 30)))
    ref = list(rechunk([(ev, tr)], 7_000))
    for sizes in ([1] * 20, [999, 1, 3000], [4999]):
        got = list(rechunk(split(ev, tr, sizes), 7_000))
        assert [(c.t_start_us, c.t_end_us) for c in got] == [(c.t_start_us, c.t_end_us) for c in ref]
        for a, b in zip(got, ref):
            np.testing.assert_array_equal(a.events, b.events)
            np.testing.assert_array_equal(a.triggers, b.triggers)


def test_offset_start_and_end(tmp_path):
    p = tmp_path / "e.raw"
    ev = make(np.arange(0, 100_000, 100))
    with open_writer(p, "evt3", SENSOR) as w:
        w.write(ev)
    # t_offset_us shifts every timestamp onto the log clock; bounds are on that clock.
    chunks = list(iter_chunks(p, chunk_us=10_000, t_offset_us=5_000_000, t_start_us=5_020_000, t_end_us=5_055_000))
    assert [(c.t_start_us, c.t_end_us) for c in chunks] == [(5_020_000, 5_030_000), (5_030_000, 5_040_000),
                                                            (5_040_000, 5_050_000), (5_050_000, 5_055_000)]
    assert [len(c) for c in chunks] == [100, 100, 100, 50]
    assert chunks[0].events["t"][0] == 5_020_000
    # A range past the data is padded with empty windows so that time keeps advancing.
    tail = list(iter_chunks(p, chunk_us=50_000, t_start_us=50_000, t_end_us=200_000))
    assert [len(c) for c in tail] == [500, 0, 0]


def test_default_start_rounds_down_to_a_chunk_multiple():
    chunks = list(rechunk([(make([123_456, 130_000]), trig([]))], 10_000))
    assert [(c.t_start_us, len(c)) for c in chunks] == [(120_000, 1), (130_000, 1)]


def test_absurd_gap_is_refused_not_iterated():
    import pytest

    from propsense.errors import PropsenseError

    epoch_us = 1_700_000_000_000_000  # a ROS stamp read with t_start_us=0
    with pytest.raises(PropsenseError, match="time jumps"):
        next(rechunk([(make([epoch_us]), trig([]))], 10_000, t_start_us=0))
