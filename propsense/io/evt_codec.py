"""Numba kernels decoding and encoding Prophesee EVT 2.0, EVT 2.1 and EVT 3.0 word streams.

The kernels are resumable: the decoder state (time base, wrap count, current row, vector
base, ...) lives in a small int64 array the caller carries from one block of words to the
next, so a file of any size is decoded block by block in bounded memory. A decoder stops
early when its output buffers could overflow on the next word and returns how many words it
consumed; the caller yields the batch and calls again from there.

Word layouts follow Prophesee's public format description (docs.prophesee.ai, "EVT 3.0
format", "EVT 2.0 format", "EVT 2.1 format").
"""

from __future__ import annotations

import numba
import numpy as np

# Decoder state slots (int64 array of length STATE_LEN).
S_TIME_HIGH = 0  # last time-high value as written in the stream (12 bits EVT3, 28 bits EVT2)
S_LOOPS = 1  # number of time-high wrap-arounds seen
S_TIME_LOW = 2  # EVT3 only
S_Y = 3  # EVT3 current row
S_BASE_X = 4  # EVT3 vector base column
S_POL = 5  # EVT3 vector polarity
S_HAVE_TIME = 6  # 1 once the first TIME_HIGH was seen (events before it have no time base)
S_ERR_CODE = 7  # 0 ok, otherwise the offending word type + 1
S_ERR_WORD = 8  # index (in the words passed) of the offending word
S_DROPPED = 9  # CD events seen before the first TIME_HIGH (dropped, like Metavision does)
STATE_LEN = 10

EVT3_TIME_HIGH_BITS = 12
EVT3_LOOP_US = 1 << 24  # TIME_HIGH (12 bits) << 12 | TIME_LOW (12 bits)
EVT2_LOOP_US = 1 << 34  # TIME_HIGH (28 bits) << 6 | 6 low bits


def new_state() -> np.ndarray:
    return np.zeros(STATE_LEN, dtype=np.int64)


@numba.njit(cache=True, nogil=True)
def decode_evt3(words, state, ev_t, ev_x, ev_y, ev_p, tr_t, tr_id, tr_p):
    """Decode EVT 3.0 16-bit ``words`` into the output arrays.

    Returns ``(words_consumed, n_events, n_triggers)``. Stops before a word that could
    overflow the outputs (a VECT_12 word adds up to 12 events, an EXT_TRIGGER one trigger)
    or at an unknown word type (state[S_ERR_CODE] set, state[S_ERR_WORD] its index).
    The capacity test runs once per stretch of words that cannot overflow, not per word.
    """
    cap_e = ev_t.shape[0]
    cap_t = tr_t.shape[0]
    th = state[S_TIME_HIGH]
    loops = state[S_LOOPS]
    tl = state[S_TIME_LOW]
    y = state[S_Y]
    bx = state[S_BASE_X]
    pol = state[S_POL]
    have = state[S_HAVE_TIME]
    dropped = state[S_DROPPED]
    ne = 0
    nt = 0
    n = words.shape[0]
    i = 0
    t = (loops << 24) | (th << 12) | tl
    while i < n:
        stretch = min(n - i, (cap_e - ne) // 12, cap_t - nt)
        if stretch <= 0:
            break
        end = i + stretch
        while i < end:
            w = np.int64(words[i])
            kind = w >> 12
            if kind == 0x2:  # EVT_ADDR_X: one event
                if have:
                    ev_t[ne] = t
                    ev_x[ne] = w & 0x7FF
                    ev_y[ne] = y
                    ev_p[ne] = (w >> 11) & 1
                    ne += 1
                else:
                    dropped += 1
            elif kind == 0x0:  # EVT_ADDR_Y (bit 11: master/slave system type, ignored)
                y = w & 0x7FF
            elif kind == 0x6:  # EVT_TIME_LOW
                tl = w & 0xFFF
                t = (loops << 24) | (th << 12) | tl
            elif kind == 0x4 or kind == 0x5:  # VECT_12 / VECT_8: a bit mask of columns from base x
                width = 12 if kind == 0x4 else 8
                mask = w & ((1 << width) - 1)
                if have:
                    b = 0
                    while mask:
                        if mask & 1:
                            ev_t[ne] = t
                            ev_x[ne] = bx + b
                            ev_y[ne] = y
                            ev_p[ne] = pol
                            ne += 1
                        mask >>= 1
                        b += 1
                else:
                    for b in range(width):
                        dropped += (mask >> b) & 1
                bx += width
            elif kind == 0x3:  # VECT_BASE_X
                bx = w & 0x7FF
                pol = (w >> 11) & 1
            elif kind == 0x8:  # EVT_TIME_HIGH: a decrease means the 24-bit timer wrapped
                new_th = w & 0xFFF
                if have and new_th < th:
                    loops += 1
                th = new_th
                have = 1
                t = (loops << 24) | (th << 12) | tl
            elif kind == 0xA:  # EXT_TRIGGER: bit 0 edge, bits 8-11 channel
                if have:
                    tr_t[nt] = t
                    tr_id[nt] = (w >> 8) & 0xF
                    tr_p[nt] = w & 1
                    nt += 1
            elif kind == 0x7 or kind == 0xE or kind == 0xF:  # CONTINUED_4, OTHERS, CONTINUED_12
                pass
            else:
                state[S_ERR_CODE] = kind + 1
                state[S_ERR_WORD] = i
                n = i  # stop both loops
                break
            i += 1
    state[S_TIME_HIGH] = th
    state[S_LOOPS] = loops
    state[S_TIME_LOW] = tl
    state[S_Y] = y
    state[S_BASE_X] = bx
    state[S_POL] = pol
    state[S_HAVE_TIME] = have
    state[S_DROPPED] = dropped
    return i, ne, nt


@numba.njit(cache=True, nogil=True)
def decode_evt2(words, state, ev_t, ev_x, ev_y, ev_p, tr_t, tr_id, tr_p):
    """Decode EVT 2.0 32-bit ``words``; same contract as :func:`decode_evt3`."""
    cap_e = ev_t.shape[0]
    cap_t = tr_t.shape[0]
    th = state[S_TIME_HIGH]
    loops = state[S_LOOPS]
    have = state[S_HAVE_TIME]
    dropped = state[S_DROPPED]
    ne = 0
    nt = 0
    n = words.shape[0]
    i = 0
    base = (loops << 34) | (th << 6)
    while i < n:
        if ne + 1 > cap_e or nt + 1 > cap_t:
            break
        w = np.int64(words[i])
        kind = w >> 28
        if kind == 0x0 or kind == 0x1:  # CD_OFF / CD_ON
            if have:
                ev_t[ne] = base | ((w >> 22) & 0x3F)
                ev_x[ne] = (w >> 11) & 0x7FF
                ev_y[ne] = w & 0x7FF
                ev_p[ne] = kind
                ne += 1
            else:
                dropped += 1
        elif kind == 0x8:  # EVT_TIME_HIGH, 28 bits of t >> 6
            new_th = w & 0xFFFFFFF
            if have and new_th < th:
                loops += 1
            th = new_th
            have = 1
            base = (loops << 34) | (th << 6)
        elif kind == 0xA:  # EXT_TRIGGER: bits 22-27 time low, 8-12 channel, bit 0 edge
            if have:
                tr_t[nt] = base | ((w >> 22) & 0x3F)
                tr_id[nt] = (w >> 8) & 0x1F
                tr_p[nt] = w & 1
                nt += 1
        elif kind == 0xE or kind == 0xF:  # OTHERS, CONTINUED
            pass
        else:
            state[S_ERR_CODE] = kind + 1
            state[S_ERR_WORD] = i
            break
        i += 1
    state[S_TIME_HIGH] = th
    state[S_LOOPS] = loops
    state[S_HAVE_TIME] = have
    state[S_DROPPED] = dropped
    return i, ne, nt


@numba.njit(cache=True, nogil=True)
def decode_evt21(words, state, ev_t, ev_x, ev_y, ev_p, tr_t, tr_id, tr_p):
    """Decode EVT 2.1 64-bit ``words`` (a CD word carries a 32-column validity mask)."""
    cap_e = ev_t.shape[0]
    cap_t = tr_t.shape[0]
    th = state[S_TIME_HIGH]
    loops = state[S_LOOPS]
    have = state[S_HAVE_TIME]
    dropped = state[S_DROPPED]
    ne = 0
    nt = 0
    n = words.shape[0]
    i = 0
    base = (loops << 34) | (th << 6)
    while i < n:
        if ne + 32 > cap_e or nt + 1 > cap_t:
            break
        w = words[i]
        kind = np.int64(w >> np.uint64(60))
        hi = np.int64(w >> np.uint64(32))
        lo = np.int64(w & np.uint64(0xFFFFFFFF))
        if kind == 0x0 or kind == 0x1:  # EVT_NEG / EVT_POS, 32 columns from x
            t = base | ((hi >> 22) & 0x3F)
            x = (hi >> 11) & 0x7FF
            y = hi & 0x7FF
            if have:
                for b in range(32):
                    if (lo >> b) & 1:
                        ev_t[ne] = t
                        ev_x[ne] = x + b
                        ev_y[ne] = y
                        ev_p[ne] = kind
                        ne += 1
            else:
                for b in range(32):
                    dropped += (lo >> b) & 1
        elif kind == 0x8:  # EVT_TIME_HIGH
            new_th = hi & 0xFFFFFFF
            if have and new_th < th:
                loops += 1
            th = new_th
            have = 1
            base = (loops << 34) | (th << 6)
        elif kind == 0xA:  # EXT_TRIGGER
            if have:
                tr_t[nt] = base | ((hi >> 22) & 0x3F)
                tr_id[nt] = (hi >> 8) & 0x1F
                tr_p[nt] = hi & 1
                nt += 1
        elif kind == 0xE or kind == 0xF:
            pass
        else:
            state[S_ERR_CODE] = kind + 1
            state[S_ERR_WORD] = i
            break
        i += 1
    state[S_TIME_HIGH] = th
    state[S_LOOPS] = loops
    state[S_HAVE_TIME] = have
    state[S_DROPPED] = dropped
    return i, ne, nt


# Encoder state slots.
E_TH_FULL = 0  # last emitted t >> 12 (with wraps), -1 before the first word
E_TL = 1  # last emitted TIME_LOW, -1 when none since the last TIME_HIGH
E_Y = 2  # last emitted row, -1 when none
E_LAST_T = 3  # last event timestamp encoded (for monotonicity across calls)
E_ERR_INDEX = 4  # set when a call refuses an event: its index ...
E_ERR_REASON = 5  # ... and why (see first_invalid_event)
ENC_STATE_LEN = 6

# A camera emits every TIME_HIGH value (one word per 4096 µs, even in silence); decoders
# rely on it to see the 24-bit wrap (ours takes any decrease as a wrap; the evt3 package
# misses wraps when TIME_HIGH jumps by 16 or more). So across a silent gap the encoder too
# writes every intermediate TIME_HIGH: 2 bytes per 4.1 ms of silence.
_MAX_TH_STEP = 1


def new_encoder_state() -> np.ndarray:
    s = np.full(ENC_STATE_LEN, -1, dtype=np.int64)
    return s


def evt3_words_bound(n_events: int, n_triggers: int, t_first: int, t_last: int, state: np.ndarray) -> int:
    """An upper bound on the words :func:`encode_evt3` writes for one call."""
    th_prev = state[E_TH_FULL] if state[E_TH_FULL] >= 0 else (t_first >> 12)
    span = max(0, (t_last >> 12) - th_prev)
    return 4 * (n_events + n_triggers) + span // _MAX_TH_STEP + 8


@numba.njit(cache=True, nogil=True)
def _encode_evt3_events_only(ev_t, ev_x, ev_y, ev_p, width, height, state, out):
    """:func:`encode_evt3` without triggers: the common case, a third faster without the merge."""
    k = 0
    last_th = state[E_TH_FULL]
    last_tl = state[E_TL]
    last_y = state[E_Y]
    last_t = state[E_LAST_T]
    for i in range(ev_t.shape[0]):
        t = ev_t[i]
        reason = _refusal(t, last_t, ev_x[i], ev_y[i], ev_p[i], width, height)
        if reason:
            state[E_ERR_INDEX] = i
            state[E_ERR_REASON] = reason
            return -1
        last_t = t
        th_full = t >> 12
        if th_full != last_th:
            if last_th >= 0:
                while th_full - last_th > _MAX_TH_STEP:
                    last_th += _MAX_TH_STEP
                    out[k] = 0x8000 | (last_th & 0xFFF)
                    k += 1
            out[k] = 0x8000 | (th_full & 0xFFF)
            k += 1
            last_th = th_full
            last_tl = -1
        tl = t & 0xFFF
        if tl != last_tl:
            out[k] = 0x6000 | tl
            k += 1
            last_tl = tl
        y = np.int64(ev_y[i])
        if y != last_y:
            out[k] = y & 0x7FF
            k += 1
            last_y = y
        out[k] = 0x2000 | ((np.int64(ev_p[i]) & 1) << 11) | (np.int64(ev_x[i]) & 0x7FF)
        k += 1
    state[E_TH_FULL] = last_th
    state[E_TL] = last_tl
    state[E_Y] = last_y
    state[E_LAST_T] = last_t
    return k


@numba.njit(cache=True, nogil=True, inline="always")
def _refusal(t, last_t, x, y, p, width, height):
    """Why an event cannot be encoded (0: it can); reasons as in :func:`first_invalid_event`."""
    if t < 0:
        return 1
    if t < last_t:
        return 2
    if x >= width or y >= height:
        return 3
    if p > 1:
        return 4
    return 0


@numba.njit(cache=True, nogil=True)
def encode_evt3(ev_t, ev_x, ev_y, ev_p, tr_t, tr_id, tr_p, width, height, state, out):
    """Encode time-sorted events (and triggers, merged in time order) as EVT 3.0 words.

    Returns the number of words written to ``out`` (size it with :func:`evt3_words_bound`),
    or -1 when an event cannot be encoded (negative or decreasing time, outside
    ``width`` x ``height``, polarity not 0/1): state[E_ERR_INDEX] / state[E_ERR_REASON] say
    which and why, and the other state slots must then be restored by the caller.
    A trigger and an event with the same timestamp: the trigger is written first. Events
    are written one per EVT_ADDR_X word; EVT_ADDR_Y and the time words only when they change.
    Validation is fused into the encoding loop: one pass over the events.
    """
    if tr_t.shape[0] == 0:
        return _encode_evt3_events_only(ev_t, ev_x, ev_y, ev_p, width, height, state, out)
    k = 0
    ne = ev_t.shape[0]
    nt = tr_t.shape[0]
    last_th = state[E_TH_FULL]
    last_tl = state[E_TL]
    last_y = state[E_Y]
    last_t = state[E_LAST_T]
    i = 0
    j = 0
    while i < ne or j < nt:
        is_trigger = j < nt and (i >= ne or tr_t[j] <= ev_t[i])
        t = tr_t[j] if is_trigger else ev_t[i]
        if not is_trigger:
            reason = _refusal(t, last_t, ev_x[i], ev_y[i], ev_p[i], width, height)
            if reason:
                state[E_ERR_INDEX] = i
                state[E_ERR_REASON] = reason
                return -1
        th_full = t >> 12
        if th_full != last_th:
            if last_th >= 0:
                while th_full - last_th > _MAX_TH_STEP:
                    last_th += _MAX_TH_STEP
                    out[k] = 0x8000 | (last_th & 0xFFF)
                    k += 1
            out[k] = 0x8000 | (th_full & 0xFFF)
            k += 1
            last_th = th_full
            last_tl = -1
        tl = t & 0xFFF
        if tl != last_tl:
            out[k] = 0x6000 | tl
            k += 1
            last_tl = tl
        if is_trigger:
            out[k] = 0xA000 | ((np.int64(tr_id[j]) & 0xF) << 8) | (np.int64(tr_p[j]) & 1)
            k += 1
            j += 1
        else:
            y = np.int64(ev_y[i])
            if y != last_y:
                out[k] = y & 0x7FF
                k += 1
                last_y = y
            out[k] = 0x2000 | ((np.int64(ev_p[i]) & 1) << 11) | (np.int64(ev_x[i]) & 0x7FF)
            k += 1
            last_t = t
            i += 1
    state[E_TH_FULL] = last_th
    state[E_TL] = last_tl
    state[E_Y] = last_y
    state[E_LAST_T] = last_t
    return k


@numba.njit(cache=True, nogil=True)
def first_invalid_event(t, x, y, p, last_t, width, height):
    """``(index, reason)`` of the first event a writer must refuse, ``(-1, 0)`` when all are fine.

    Reasons: 1 negative time, 2 time before the previous event, 3 outside the sensor,
    4 polarity not 0/1.
    """
    prev = last_t
    for i in range(t.shape[0]):
        ti = t[i]
        if ti < 0:
            return i, 1
        if ti < prev:
            return i, 2
        if x[i] >= width or y[i] >= height:
            return i, 3
        if p[i] > 1:
            return i, 4
        prev = ti
    return -1, 0


# libcaer_cmp (event_camera_codecs' compressed encoding of iniVation cameras) state slots.
C_X = 0
C_BASE_Y = 1
C_POL = 2
C_ERR = 3
C_OUTSIDE = 4  # events outside width x height, dropped (as event_camera_codecs does)
CMP_STATE_LEN = 5


@numba.njit(cache=True, nogil=True)
def decode_libcaer_cmp(words, state, time_base_ns, width, height, ev_t, ev_x, ev_y, ev_p):
    """Decode one ``libcaer_cmp`` packet (16-bit words; codes 0 TIME_HIGH, 1 TIME_LOW,
    2 ADDR_X, 3 ADDR_Y + polarity (emits), 4 VECT_BASE_Y + polarity, 5 VECT_8 (8 rows from
    the base, which then advances by 8)).

    Time restarts at each packet: t [µs] = (time_base_ns + (high << 12 | low) * 1000) // 1000.
    The column and vector base carry over between packets. Returns the number of events;
    the caller sizes the outputs to at least 8 x len(words).
    """
    ex = state[C_X]
    by = state[C_BASE_Y]
    pol = state[C_POL]
    outside = state[C_OUTSIDE]
    high = np.int64(0)
    low = np.int64(0)
    t = time_base_ns // 1000
    ne = 0
    for i in range(words.shape[0]):
        w = np.int64(words[i])
        code = w >> 12
        if code == 0:
            high = (w & 0xFFF) << 12
            t = (time_base_ns + (high | low) * 1000) // 1000
        elif code == 1:
            low = w & 0xFFF
            t = (time_base_ns + (high | low) * 1000) // 1000
        elif code == 2:
            ex = w & 0x7FF
        elif code == 3:
            y = w & 0x7FF
            if ex < width and y < height:
                ev_t[ne] = t
                ev_x[ne] = ex
                ev_y[ne] = y
                ev_p[ne] = (w >> 11) & 1
                ne += 1
            else:
                outside += 1
        elif code == 4:
            by = w & 0x7FF
            pol = (w >> 11) & 1
        elif code == 5:
            for b in range(8):
                if (w >> b) & 1:
                    y = by + b
                    if ex < width and y < height:
                        ev_t[ne] = t
                        ev_x[ne] = ex
                        ev_y[ne] = y
                        ev_p[ne] = pol
                        ne += 1
                    else:
                        outside += 1
            by += 8
        else:
            state[C_ERR] = code + 1
            break
    state[C_X] = ex
    state[C_BASE_Y] = by
    state[C_POL] = pol
    state[C_OUTSIDE] = outside
    return ne


@numba.njit(cache=True, nogil=True)
def first_bad_event(t, x, y, last_t, width, height):
    """``(index, reason)`` of the first event out of time order (1) or outside the sensor
    (2) in a decoded batch, ``(-1, 0)`` when all are fine; one pass, no temporaries."""
    prev = last_t
    for i in range(t.shape[0]):
        ti = t[i]
        if ti < prev:
            return i, 1
        if x[i] >= width or y[i] >= height:
            return i, 2
        prev = ti
    return -1, 0


@numba.njit(cache=True, nogil=True)
def decode_dat(words, state, ev_t, ev_x, ev_y, ev_p):
    """Decode DAT CD records (``words`` (n, 2) uint32: t, then x | y << 14 | p << 28).

    ``state`` = [previous raw t (-1 before the first), number of 32-bit wraps]; a decrease of
    more than 2^31 µs is a wrap of the 32-bit timer.
    """
    prev = state[0]
    wraps = state[1]
    half = np.int64(1) << 31
    for i in range(words.shape[0]):
        t = np.int64(words[i, 0])
        if prev >= 0 and t - prev < -half:
            wraps += 1
        prev = t
        d = np.int64(words[i, 1])
        ev_t[i] = t + (wraps << 32)
        ev_x[i] = d & 0x3FFF
        ev_y[i] = (d >> 14) & 0x3FFF
        ev_p[i] = 1 if (d >> 28) else 0
    state[0] = prev
    state[1] = wraps
