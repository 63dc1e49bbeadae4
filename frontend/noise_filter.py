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
"""

from __future__ import annotations

import numba
import numpy as np

from propsense.events import EVENT_DTYPE

# Last-timestamp maps hold int32 microseconds relative to ``base`` (half the memory traffic of
# int64); ``base`` moves forward before the offsets could overflow.
_NEVER = np.int32(-(2**31))
_REBASE_AFTER_US = 2**30


@numba.njit(cache=True, nogil=True)
def _baf_kernel(ev, base, last, window_us, keep, out):
    n_kept = 0
    for i in range(ev.shape[0]):
        e = ev[i]
        ti = e.t - base
        xi = np.int64(e.x) + 1
        yi = np.int64(e.y) + 1
        lo = ti - window_us
        ok = (
            last[yi - 1, xi - 1] >= lo or last[yi - 1, xi] >= lo or last[yi - 1, xi + 1] >= lo
            or last[yi, xi - 1] >= lo or last[yi, xi + 1] >= lo
            or last[yi + 1, xi - 1] >= lo or last[yi + 1, xi] >= lo or last[yi + 1, xi + 1] >= lo
        )
        last[yi, xi] = ti
        keep[i] = ok
        if ok:
            out[n_kept] = e
            n_kept += 1
    return n_kept


@numba.njit(cache=True, nogil=True)
def _stc_kernel(ev, base, last_by_pol, window_us, min_support, keep, out):
    n_kept = 0
    for i in range(ev.shape[0]):
        e = ev[i]
        ti = e.t - base
        xi = np.int64(e.x) + 1
        yi = np.int64(e.y) + 1
        last = last_by_pol[np.int64(e.p != 0)]
        lo = ti - window_us
        s = 0
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                if (dx != 0 or dy != 0) and last[yi + dy, xi + dx] >= lo:
                    s += 1
        last[yi, xi] = ti
        ok = s >= min_support
        keep[i] = ok
        if ok:
            out[n_kept] = e
            n_kept += 1
    return n_kept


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
        shape = (self.height + 2, self.width + 2)
        if mode == "stc":
            self._last = np.full((2,) + shape, _NEVER, dtype=np.int32)
        elif mode == "baf":
            self._last = np.full(shape, _NEVER, dtype=np.int32)
        else:
            self._last = None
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
        if int(t_first) - self._base > _REBASE_AFTER_US and self._last is not None:
            shift = int(t_first) - self._base - 2 * int(self.window_us)
            moved = self._last.astype(np.int64) - shift
            self._last[...] = np.maximum(moved, int(_NEVER)).astype(np.int32)
            self._base += shift

    def filter(self, events: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(kept events, keep mask) of one chunk; updates the carried state."""
        if events.dtype != EVENT_DTYPE:
            events = events.astype(EVENT_DTYPE)
        n = len(events)
        self.n_in += n
        if n == 0:
            return events[:0], np.zeros(0, dtype=bool)
        x, y = events["x"], events["y"]
        inside = None
        if int(x.max()) >= self.width or int(y.max()) >= self.height:
            inside = (x < self.width) & (y < self.height)
            self.n_out_of_sensor += int(n - inside.sum())
        if self.mode == "none":
            keep = np.ones(n, dtype=bool) if inside is None else inside.copy()
            self.n_kept += int(keep.sum())
            return (events if inside is None else events[keep]), keep
        sub = events if inside is None else events[inside]
        keep_sub = np.empty(len(sub), dtype=np.bool_)
        out = np.empty(len(sub), dtype=EVENT_DTYPE)
        k = 0
        start = 0
        while start < len(sub):
            # One kernel call per span the int32 offsets can hold (a 10 ms chunk is always one).
            t_first = int(sub["t"][start])
            self._rebase(t_first)
            stop = len(sub)
            if int(sub["t"][-1]) - self._base >= 2**31 - 1:
                stop = int(np.searchsorted(sub["t"], self._base + _REBASE_AFTER_US, side="left"))
                stop = max(stop, start + 1)
            base = np.int64(self._base)
            part, keep_part = sub[start:stop], keep_sub[start:stop]
            if self.mode == "baf":
                k += _baf_kernel(part, base, self._last, self.window_us, keep_part, out[k:])
            else:
                k += _stc_kernel(part, base, self._last, self.window_us, self.min_support, keep_part, out[k:])
            start = stop
        self.n_kept += int(k)
        if inside is None:
            return out[:k], keep_sub
        keep = np.zeros(n, dtype=bool)
        keep[np.flatnonzero(inside)] = keep_sub
        return out[:k], keep

    def keep_mask(self, events: np.ndarray) -> np.ndarray:
        """Boolean mask of the events that pass; updates the carried state."""
        return self.filter(events)[1]

    def __call__(self, events: np.ndarray) -> np.ndarray:
        """The events that pass (a new array of ``EVENT_DTYPE``); updates the carried state."""
        return self.filter(events)[0]
