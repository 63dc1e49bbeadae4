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

Speed: one flat int32 map, the two STC polarity maps interleaved (a pixel's OFF and ON entries
side by side), the support test as the maximum of the 8 neighbours' entries (min_support 1),
the kept events written without a branch, and the map rows of the events ahead prefetched:
background events land anywhere on the sensor and their map rows are cache misses. The same
pass can accumulate the kept events into the CC frame and the re-detection windows (see
:meth:`NoiseFilter.filter`), so the frontend reads each event once for all three.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from propsense.events import EVENT_DTYPE

from .detection import _add_to_window

# Last-timestamp maps hold int32 microseconds relative to ``base`` (half the memory traffic of
# int64); ``base`` moves forward before the offsets could overflow.
_NEVER = np.int32(-(2**31))
_REBASE_AFTER_US = 2**30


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


@numba.njit(cache=True, nogil=True)
def _pass_kernel(ev, base, last, row, step, polarity_offset, window_us, min_support, pass_all, width, height,
                 keep, out, frame, col_of_x, row_of_y, owner, ox, oy, mom, bbox):
    """One pass over a chunk's events: the filter, then for each kept event its copy to ``out``,
    its frame cell (when ``frame`` is not empty) and its re-detection window (when ``owner`` is not
    empty; see :func:`frontend.detection._add_to_window`). ``last`` is the flat last-timestamp map
    with ``row`` entries per image row and ``step`` per pixel; the STC's two polarity maps are
    interleaved (``step`` 2, ``polarity_offset`` 1: a pixel's OFF and ON entries share a cache
    line). ``keep`` (empty: not written) gets the per-event outcome. Returns (kept, outside)."""
    n_kept = 0
    n_out = 0
    n = ev.shape[0]
    do_frame = frame.shape[0] > 0
    n_win = owner.size
    write_keep = keep.shape[0] > 0
    for i in range(n):
        if not pass_all and i + _PREFETCH_AHEAD < n:
            f = ev[i + _PREFETCH_AHEAD]
            if f.x < width and f.y < height:
                cf = (np.int64(f.y) + 1) * row + step * (np.int64(f.x) + 1)
                _prefetch(last, cf - row)
                _prefetch(last, cf)
                _prefetch(last, cf + row)
        e = ev[i]
        x = np.int64(e.x)
        y = np.int64(e.y)
        if x >= width or y >= height:
            if write_keep:
                keep[i] = False
            n_out += 1
            continue
        ok = True
        if not pass_all:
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
        if write_keep:
            keep[i] = ok
        # Written whatever the outcome, counted only when kept: no branch on a coin-flip outcome.
        out[n_kept] = e
        n_kept += ok
        if ok and (do_frame or n_win):
            if do_frame:
                r = row_of_y[y]
                cc = col_of_x[x]
                if r >= 0 and cc >= 0:
                    v = frame[r, cc]
                    if v < 65535:
                        frame[r, cc] = v + 1
            if n_win:
                _add_to_window(x, y, owner, ox, oy, mom, bbox)
    return n_kept, n_out


_NO_FRAME = np.zeros((0, 0), dtype=np.uint16)
_NO_LUT = np.zeros(0, dtype=np.int32)
_NO_OWNER = np.zeros((0, 0), dtype=np.uint8)
_NO_MOM = np.zeros((0, 6))
_NO_BBOX = np.zeros((0, 4), dtype=np.int64)


class NoiseFilter:
    """Streaming noise filter over a ``width`` x ``height`` sensor.

    ``mode`` is ``"stc"``, ``"baf"`` or ``"none"``; ``window_us`` is Δt [µs]; ``min_support``
    the number of same-polarity neighbours the STC needs. Events outside the sensor are dropped
    (counted in ``n_out_of_sensor``) rather than written out of bounds.
    """

    def __init__(self, width: int, height: int, mode: str = "stc", window_us: int = 2000, min_support: int = 1):
        if mode not in ("stc", "baf", "none"):
            raise ValueError(f"unknown noise filter mode {mode!r}")
        self.width, self.height, self.mode = int(width), int(height), mode
        self.window_us = np.int64(window_us)
        self.min_support = int(min_support)
        # One flat map; a pixel's STC entries (OFF, ON) sit side by side, so both polarities of
        # an edge share cache lines. Padded by one pixel on each side.
        self._step = 2 if mode == "stc" else 1
        self._row = self._step * (self.width + 2)
        self._last = np.full((self.height + 2) * self._row, _NEVER, dtype=np.int32)
        self._base: int | None = None
        self.n_in = 0
        self.n_kept = 0
        self.n_out_of_sensor = 0

    def _rebase(self, t_first: int) -> None:
        if self._base is None:
            self._base = int(t_first) - int(self.window_us) - 1
            return
        if int(t_first) - self._base < 0:
            raise ValueError("events go back in time across chunks")
        if int(t_first) - self._base > _REBASE_AFTER_US:
            shift = int(t_first) - self._base - 2 * int(self.window_us)
            moved = self._last.astype(np.int64) - shift
            self._last[...] = np.maximum(moved, int(_NEVER)).astype(np.int32)
            self._base += shift

    def filter(self, events: np.ndarray, frame=None, windows=None, want_mask: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(kept events, keep mask) of one chunk; updates the carried state.

        In the same pass over the events (one read of each event instead of three):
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
        counts, col_of_x, row_of_y = frame if frame is not None else (_NO_FRAME, _NO_LUT, _NO_LUT)
        if windows is not None and windows.owner.size:
            owner, ox, oy, mom, bbox = windows.owner, windows.ox, windows.oy, windows.mom, windows.bbox
        else:
            owner, ox, oy, mom, bbox = _NO_OWNER, 0, 0, _NO_MOM, _NO_BBOX
        pass_all = self.mode == "none"
        k = 0
        start = 0
        while start < n:
            # One kernel call per span the int32 offsets can hold (a 10 ms chunk is always one).
            self._rebase(int(events["t"][start]))
            stop = n
            if not pass_all and int(events["t"][-1]) - self._base >= 2**31 - 1:
                stop = int(np.searchsorted(events["t"], self._base + _REBASE_AFTER_US, side="left"))
                stop = max(stop, start + 1)
            kept, outside = _pass_kernel(events[start:stop], np.int64(self._base), self._last, self._row,
                                         self._step, int(self.mode == "stc"), self.window_us, self.min_support,
                                         pass_all, self.width, self.height, keep[start:stop] if want_mask else keep,
                                         out[k:], counts,
                                         col_of_x, row_of_y, owner, ox, oy, mom, bbox)
            k += kept
            self.n_out_of_sensor += outside
            start = stop
        self.n_kept += int(k)
        return out[:k], keep

    def keep_mask(self, events: np.ndarray) -> np.ndarray:
        """Boolean mask of the events that pass; updates the carried state."""
        return self.filter(events)[1]

    def __call__(self, events: np.ndarray) -> np.ndarray:
        """The events that pass (a new array of ``EVENT_DTYPE``); updates the carried state."""
        return self.filter(events)[0]
