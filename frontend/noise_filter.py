"""Spatio-temporal noise filters with state carried across chunks (paper Sec. III-B).

Background activity (thermal and leak events) fires isolated pixels at random times; a moving
contrast edge fires neighbouring pixels within a short time of each other. Both filters keep
a map of the last timestamp of every pixel (padded by one pixel on each side so that the
8-neighbourhood never leaves the array) and let an event e_i = (x_i, y_i, t_i, p_i) pass when

* ``"baf"`` (background activity, Delbruck 2008; dv-processing's
  ``BackgroundActivityNoiseFilter``): some 8-neighbour n has ``t_i - T(n) <= Δt``;
* ``"stc"`` (spatio-temporal contrast): at least ``min_support`` 8-neighbours n have
  ``t_i - T_{p_i}(n) <= Δt`` with ``T_p`` the last-timestamp map of polarity ``p`` only.

Either way the event then writes its own pixel's entry (``T`` or ``T_{p_i}``), whether it
passed or not, so a burst of noise at one pixel cannot support itself.

Speed: one flat map of int16 offsets from a moving base (3.7 MB for the STC at 1280x720: a
quarter of int64 timestamps, half of int32; 15 % less time per event in the frontend than
int32 on `validation`), the two STC polarity maps interleaved (a pixel's OFF and ON entries
side by side), the support test as the maximum of the 8 neighbours' entries (min_support 1),
the kept events written without a branch, and the map rows of the events ahead prefetched:
background events land anywhere on the sensor and their map rows are cache misses. The kept
events are then accumulated into the CC frame or the re-detection windows' per-pixel counts by
a second, tight pass over them (see :meth:`NoiseFilter.filter`): folding the accumulation into
the filter's loop cost more (21-24 against 19 ns per event with it in a replay of `validation`).

The offsets are exact: int16 offsets span 65.5 ms, so before a span of events would leave them
the base moves (putting the span's first event at never + 1 + 2 Δt, see ``NoiseFilter._rebase``)
and the map is shifted in one vectorised sweep (every ~61 ms of events with Δt = 2 ms, 0.2 to
0.45 ms each), entries older than the window saturating at "never" (they cannot support any
later event, so nothing changes). A window too long for int16 spans
(Δt > 8 ms) gets int32 offsets.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from propsense.events import EVENT_DTYPE

from .detection import _fold_window_hist
from .event_frame import _accumulate

# The int32 maps' "never" (the int16 maps use -32768).
_NEVER = np.int32(-(2**31))


@numba.njit(cache=True, nogil=True)
def _shift_map16(last, shift, never):
    """last − shift for an int16 map, saturating at ``never`` (one vectorised sweep; int32
    arithmetic: the shift may exceed int16)."""
    lim = np.int32(never + shift)
    sh = np.int32(shift)
    nv = np.int16(never)
    for i in range(last.shape[0]):
        v = np.int32(last[i])
        last[i] = np.int16(v - sh) if v >= lim else nv


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Hint the CPU to fetch ``arr[idx]`` (1-D) into the cache (LLVM's prefetch; never faults)."""
    sig = types.void(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, signature.args[0], ary, [args[1]], wraparound=False)
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0")
        # write access, high locality, data cache
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 1), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


# Events ahead whose map rows are prefetched: background events land anywhere on the sensor, so
# their rows of the 7 MB map are cache misses; fetched this far ahead they overlap (measured on
# `validation`: ~25% less time per event with the map evicted, as between two chunks).
_PREFETCH_AHEAD = 24


@numba.njit(cache=True, nogil=True, inline="always")
def _prefetch_rows(ev, j, row, step, limit, last):
    """Prefetch the three map rows event ``j`` will read (an address past the map is skipped)."""
    f = ev[j]
    cf = (np.int64(f.y) + 1) * row + step * (np.int64(f.x) + 1)
    if cf + row < limit:
        _prefetch(last, cf - row)
        _prefetch(last, cf)
        _prefetch(last, cf + row)


@numba.njit(cache=True, nogil=True, inline="always")
def _supported(e, x, y, base, last, row, step, polarity_offset, window_us, min_support):
    """The filter's test for event ``e`` at pixel (x, y), then its own map entry written: with
    ``min_support`` 1 the maximum of the 8 neighbours' entries against t − Δt (one compare, no
    branch), else the count of neighbours within Δt."""
    ti = np.int32(e.t - base)
    c = (y + 1) * row + step * (x + 1) + polarity_offset * np.int64(e.p != 0)
    u = c - row
    d = c + row
    lo = np.int32(ti - window_us)
    if min_support <= 1:
        m = max(max(max(last[u - step], last[u]), max(last[u + step], last[c - step])),
                max(max(last[c + step], last[d - step]), max(last[d], last[d + step])))
        ok = m >= lo
    else:
        s = ((last[u - step] >= lo) + (last[u] >= lo) + (last[u + step] >= lo) + (last[c - step] >= lo)
             + (last[c + step] >= lo) + (last[d - step] >= lo) + (last[d] >= lo) + (last[d + step] >= lo))
        ok = s >= min_support
    last[c] = ti
    return ok


@numba.njit(cache=True, nogil=True)
def _filter_kernel(ev, base, last, row, step, polarity_offset, window_us, min_support, width, height, keep, out):
    """The filter over a chunk's events: kept events copied to ``out`` (written whatever the
    outcome, counted only when kept: no branch on a coin-flip outcome), ``keep`` (empty: not
    written) the per-event outcome. ``last`` is the flat last-timestamp map with ``row`` entries
    per image row and ``step`` per pixel; the STC's two polarity maps are interleaved (``step``
    2, ``polarity_offset`` 1: a pixel's OFF and ON entries share a cache line). Returns (kept,
    outside the sensor)."""
    n_kept = 0
    n_out = 0
    n = ev.shape[0]
    write_keep = keep.shape[0] > 0
    limit = last.shape[0]
    for i in range(n):
        if i + _PREFETCH_AHEAD < n:
            _prefetch_rows(ev, i + _PREFETCH_AHEAD, row, step, limit, last)
        e = ev[i]
        x = np.int64(e.x)
        y = np.int64(e.y)
        if x >= width or y >= height:
            if write_keep:
                keep[i] = False
            n_out += 1
            continue
        ok = _supported(e, x, y, base, last, row, step, polarity_offset, window_us, min_support)
        if write_keep:
            keep[i] = ok
        out[n_kept] = e
        n_kept += ok
    return n_kept, n_out


@numba.njit(cache=True, nogil=True)
def _count_in_box(ev, ox, oy, oh, ow, hist):
    """Count every event of ``ev`` inside the ``oh`` x ``ow`` pixel box from (``ox``, ``oy``)
    in its pixel of ``hist`` (flat; slot oh · ow takes the events outside the box, so that
    every event adds one count somewhere without a branch). :func:`frontend.detection._fold_window_hist`
    then sums the pixels into each window's moments: one count per event instead of ten sums
    and extrema per event, which serialise on the few rows of the window they all go to."""
    uh = np.uint64(oh)
    uw = np.uint64(ow)
    none = uh * uw
    for i in range(ev.shape[0]):
        xx = np.uint64(np.int64(ev[i].x) - ox)  # wraps to a huge value left of / above the box
        yy = np.uint64(np.int64(ev[i].y) - oy)
        inside = (xx < uw) & (yy < uh)
        k = yy * uw + xx if inside else none
        hist[k] += 1


@numba.njit(cache=True, nogil=True)
def _copy_in_sensor(ev, width, height, keep, out):
    """Mode "none": every event inside the sensor passes."""
    n_kept = 0
    n_out = 0
    write_keep = keep.shape[0] > 0
    for i in range(ev.shape[0]):
        e = ev[i]
        ok = np.int64(e.x) < width and np.int64(e.y) < height
        if write_keep:
            keep[i] = ok
        out[n_kept] = e
        n_kept += ok
        n_out += not ok
    return n_kept, n_out


class NoiseFilter:
    """Streaming noise filter over a ``width`` x ``height`` sensor.

    ``mode`` is ``"stc"``, ``"baf"`` or ``"none"``; ``window_us`` is Δt [µs]; ``min_support``
    the number of same-polarity neighbours the STC needs. Events outside the sensor are dropped
    (counted in ``n_out_of_sensor``) rather than written out of bounds. ``map_bits`` 16 or 32:
    the map's offsets (same results; 16 is faster, and falls back to 32 for Δt > 8 ms).
    """

    def __init__(self, width: int, height: int, mode: str = "stc", window_us: int = 2000, min_support: int = 1,
                 map_bits: int = 16):
        if mode not in ("stc", "baf", "none"):
            raise ValueError(f"unknown noise filter mode {mode!r}")
        self.width, self.height, self.mode = int(width), int(height), mode
        self.window_us = np.int64(window_us)
        self.min_support = int(min_support)
        # One flat map; a pixel's STC entries (OFF, ON) sit side by side, so both polarities of
        # an edge share cache lines. Padded by one pixel on each side.
        self._step = 2 if mode == "stc" else 1
        self._row = self._step * (self.width + 2)
        # int16 offsets (half the map of int32, more of it stays in cache) when the window leaves
        # room for spans of tens of ms between two rebases of the map.
        dtype = np.int16 if map_bits == 16 else np.int32
        self._never = int(np.iinfo(dtype).min)
        self._max_offset = int(np.iinfo(dtype).max)
        if self._max_offset - self._never < 8 * int(self.window_us) + 4:
            dtype, self._never, self._max_offset = np.int32, int(_NEVER), 2**31 - 1
        self._last = np.full((self.height + 2) * self._row, self._never, dtype=dtype)
        self._base: int | None = None
        self._hist = np.zeros(0, dtype=np.int32)  # per-pixel counts of the re-detection windows' box
        self.n_in = 0
        self.n_kept = 0
        self.n_out_of_sensor = 0

    def _rebase(self, t_first: int, t_last: int) -> None:
        """Move ``base`` (and the map's offsets) so that the span from ``t_first`` fits the
        offsets as far as possible; only when ``t_last`` would not fit. Offsets run from
        never + 1 to max: the base puts ``t_first`` at never + 1 + 2 Δt, so that every entry
        the span's events (even up to Δt earlier) can still find within Δt stays above "never"
        and the span runs for max − never − 1 − 2 Δt µs (61.5 ms for int16 and Δt = 2 ms). Entries older than the
        window saturate at "never": they can support no later event."""
        w = int(self.window_us)
        # t_first at never + 1 + 2 Δt: events up to Δt earlier (overlapping chunks) still fit
        base = int(t_first) - self._never - 1 - 2 * w
        if self._base is None:
            self._base = base
            return
        if int(t_first) - self._base < self._never + 1 + w:
            raise ValueError("events go back in time across chunks")
        if int(t_last) - self._base > self._max_offset:
            shift = base - self._base
            if shift > 0:
                if shift >= self._max_offset - self._never:  # every entry is then older than the window
                    self._last.fill(self._never)
                elif self._last.dtype == np.int16:
                    _shift_map16(self._last, np.int32(shift), np.int32(self._never))
                else:
                    moved = self._last.astype(np.int64) - shift
                    self._last[...] = np.maximum(moved, self._never).astype(self._last.dtype)
                self._base = base

    def filter(self, events: np.ndarray, frame=None, windows=None, want_mask: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(kept events, keep mask) of one chunk; updates the carried state.

        The kept events are also accumulated (a second, tight pass over them, still in cache):
        ``frame`` = (counts, col_of_x, row_of_y) adds every kept event to its cell of the
        zeroed count image (as :func:`frontend.event_frame.accumulate_frame`), and
        ``windows`` (:class:`frontend.detection.RedetectWindows`) sums the kept events of each
        re-detection window. ``want_mask`` False: the mask is not filled (an empty array).
        """
        if events.dtype != EVENT_DTYPE:
            events = events.astype(EVENT_DTYPE)
        n = len(events)
        self.n_in += n
        keep = np.empty(n if want_mask else 0, dtype=np.bool_)
        out = np.empty(n, dtype=EVENT_DTYPE)
        if n == 0:
            return out, keep
        if self.mode == "none":
            k, outside = _copy_in_sensor(events, self.width, self.height, keep, out)
            self.n_out_of_sensor += outside
        else:
            min_support = self.min_support if self.mode == "stc" else 1
            polarity_offset = int(self.mode == "stc")
            k = 0
            start = 0
            t = events["t"]
            t_end = int(t[-1])
            while start < n:
                # One kernel call per span the int16 offsets can hold (a 10 ms chunk is always one).
                self._rebase(int(t[start]), t_end)
                stop = n
                if t_end - self._base > self._max_offset:
                    stop = int(np.searchsorted(t, self._base + self._max_offset, side="right"))
                    stop = max(stop, start + 1)
                kept, outside = _filter_kernel(
                    events[start:stop], np.int64(self._base), self._last, self._row, self._step, polarity_offset,
                    self.window_us, min_support, self.width, self.height, keep[start:stop] if want_mask else keep,
                    out[k:])
                k += kept
                self.n_out_of_sensor += outside
                start = stop
        kept = out[:k]
        self.n_kept += int(k)
        # The accumulations as separate passes over the kept events: measured on a replay of
        # `validation`, 19 ns per event with the filter against 21-24 ns when they were folded into
        # the filter's loop (their stores then queue behind the map's cache misses).
        if frame is not None:
            _accumulate(kept, frame[1], frame[2], frame[0])
        if windows is not None and windows.owner.size > 0:
            oh, ow = windows.owner.shape
            if len(self._hist) < oh * ow + 1:
                self._hist = np.zeros(oh * ow + 1, dtype=np.int32)
            hist = self._hist[: oh * ow + 1]  # all zeros: the fold zeroes what it used
            _count_in_box(kept, windows.ox, windows.oy, oh, ow, hist)
            _fold_window_hist(windows.win, windows.owner, hist, windows.ox, windows.oy, windows.acc, windows.box)
        return kept, keep

    def keep_mask(self, events: np.ndarray) -> np.ndarray:
        """Boolean mask of the events that pass; updates the carried state."""
        return self.filter(events)[1]

    def __call__(self, events: np.ndarray) -> np.ndarray:
        """The events that pass (a new array of ``EVENT_DTYPE``); updates the carried state."""
        return self.filter(events)[0]
