"""Re-chunking a stream of ``(events, triggers)`` batches into fixed time windows."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

from ..errors import PropsenseError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, EventChunk


# More windows than this between two timestamps (27.8 h at 10 ms) is a wrong t_start_us or a
# corrupt time stamp, not a recording: refuse instead of yielding empty chunks for hours.
MAX_WINDOWS_PER_GAP = 10_000_000


def rechunk(batches: Iterable[tuple[np.ndarray, np.ndarray]], chunk_us: int, t_offset_us: int = 0,
            t_start_us: int | None = None, t_end_us: int | None = None) -> Iterator[EventChunk]:
    """Fixed windows ``[t0 + k*chunk_us, t0 + (k+1)*chunk_us)`` over time-ordered batches.

    ``t_offset_us`` is added to every timestamp first (event clock -> log clock); the
    window bounds are on the shifted clock. ``t0`` is ``t_start_us`` when given, else the
    first timestamp (event or trigger) rounded down to a multiple of ``chunk_us``. Windows
    are back to back and an empty window still yields an (empty) chunk. Without
    ``t_end_us`` the last window is the one holding the last event; with it, windows stop
    at ``t_end_us`` and the last one is cut short there. Splitting is by ``searchsorted``
    on each batch, carrying the unfinished window's pieces to the next batch.
    """
    chunk_us = int(chunk_us)
    if chunk_us <= 0:
        raise PropsenseError(f"chunk length must be a positive number of microseconds, not {chunk_us}")
    if t_start_us is not None and t_end_us is not None and t_end_us <= t_start_us:
        raise PropsenseError(f"empty time range: t_end_us {t_end_us} <= t_start_us {t_start_us}")
    t0: int | None = None if t_start_us is None else int(t_start_us)
    pend_ev: list[np.ndarray] = []
    pend_tr: list[np.ndarray] = []
    k = 0  # index of the window being filled

    def window(kk: int) -> tuple[int, int]:
        a = t0 + kk * chunk_us
        b = a + chunk_us
        if t_end_us is not None:
            b = min(b, int(t_end_us))
        return a, b

    def take(parts: list[np.ndarray], dtype) -> np.ndarray:
        if not parts:
            return np.zeros(0, dtype)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    for events, triggers in batches:
        if t_offset_us:
            events = events.copy()
            events["t"] += t_offset_us
            triggers = triggers.copy()
            triggers["t"] += t_offset_us
        if t0 is None:
            firsts = [int(a["t"][0]) for a in (events, triggers) if len(a)]
            if not firsts:
                continue
            t0 = (min(firsts) // chunk_us) * chunk_us
        if t_start_us is not None:
            events = events[np.searchsorted(events["t"], t0, side="left"):]
            triggers = triggers[np.searchsorted(triggers["t"], t0, side="left"):]
        stop = False
        if t_end_us is not None:
            if len(events) and events["t"][-1] >= t_end_us:
                events = events[: np.searchsorted(events["t"], t_end_us, side="left")]
                stop = True
            if len(triggers) and triggers["t"][-1] >= t_end_us:
                triggers = triggers[: np.searchsorted(triggers["t"], t_end_us, side="left")]
                stop = True
        last = max([int(a["t"][-1]) for a in (events, triggers) if len(a)], default=None)
        if last is not None:
            k_last = (last - t0) // chunk_us  # window of the newest timestamp in this batch
            if k_last - k > MAX_WINDOWS_PER_GAP:
                raise PropsenseError(
                    f"time jumps from window start {t0 + k * chunk_us} us to {last} us: more than "
                    f"{MAX_WINDOWS_PER_GAP:,} windows of {chunk_us} us; check t_start_us or the file's timestamps")
            if k_last > k:
                # Windows k .. k_last-1 are complete: cut this batch at their boundaries.
                bounds = t0 + chunk_us * np.arange(k + 1, k_last + 1, dtype=np.int64)
                ie = np.searchsorted(events["t"], bounds, side="left")
                it = np.searchsorted(triggers["t"], bounds, side="left")
                pe = pt = 0
                for j in range(len(bounds)):
                    pend_ev.append(events[pe: ie[j]])
                    pend_tr.append(triggers[pt: it[j]])
                    a, b = window(k)
                    yield EventChunk(a, b, take(pend_ev, EVENT_DTYPE), take(pend_tr, TRIGGER_DTYPE))
                    pend_ev, pend_tr = [], []
                    pe, pt = ie[j], it[j]
                    k += 1
                events, triggers = events[pe:], triggers[pt:]
            if len(events):
                pend_ev.append(events)
            if len(triggers):
                pend_tr.append(triggers)
        if stop:
            break
    if t0 is None:
        if t_start_us is None or t_end_us is None:
            return  # an empty stream and no range asked for: nothing to yield
        t0 = int(t_start_us)
    a, b = window(k)
    yield EventChunk(a, b, take(pend_ev, EVENT_DTYPE), take(pend_tr, TRIGGER_DTYPE))
    k += 1
    if t_end_us is not None:
        if (int(t_end_us) - (t0 + k * chunk_us)) // chunk_us > MAX_WINDOWS_PER_GAP:
            raise PropsenseError(f"t_end_us {t_end_us} lies more than {MAX_WINDOWS_PER_GAP:,} windows of {chunk_us} us "
                                 f"after the last event; check t_end_us")
        while t0 + k * chunk_us < t_end_us:
            a, b = window(k)
            yield EventChunk(a, b, np.zeros(0, EVENT_DTYPE), np.zeros(0, TRIGGER_DTYPE))
            k += 1
