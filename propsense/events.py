"""The event record every reader yields and every stage consumes.

``EVENT_DTYPE`` is a numpy structured dtype, one row per change-detection (CD) event:

========  ========  ==========================================================
field     type      meaning
========  ========  ==========================================================
``t``     int64     timestamp in microseconds on the event clock
``x``     uint16    pixel column, 0 at the left, < sensor width
``y``     uint16    pixel row, 0 at the top, < sensor height
``p``     uint8     polarity: 1 = ON (brightness increase), 0 = OFF
========  ========  ==========================================================

The paper writes polarity as p in {-1, +1}; ``signed_polarity`` converts.
External-trigger events are kept apart in ``TRIGGER_DTYPE`` (``t`` int64 µs, ``id`` uint8
channel, ``p`` uint8 edge: 1 rising, 0 falling) and are never counted as CD events.

Within one stream, ``t`` is non-decreasing; readers check this and raise a
:class:`~propsense.errors.FormatError` when a file breaks it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("id", "u1"), ("p", "u1")])

DEFAULT_CHUNK_US = 10_000


def empty_events(n: int = 0) -> np.ndarray:
    """A zero-filled event array of length ``n``."""
    return np.zeros(n, dtype=EVENT_DTYPE)


def empty_triggers(n: int = 0) -> np.ndarray:
    return np.zeros(n, dtype=TRIGGER_DTYPE)


def signed_polarity(events: np.ndarray) -> np.ndarray:
    """Polarity as the paper writes it, p in {-1, +1} (int8)."""
    return events["p"].astype(np.int8) * 2 - 1


@dataclass(frozen=True)
class SensorSize:
    width: int
    height: int

    def __str__(self) -> str:
        return f"{self.width}x{self.height}"


@dataclass
class EventChunk:
    """Events of one fixed time window ``[t_start_us, t_end_us)``.

    Chunks are yielded back to back by :func:`propsense.io.iter_chunks`; an empty window
    still yields a chunk (with zero events) so that downstream stages see time advance.
    """

    t_start_us: int
    t_end_us: int
    events: np.ndarray
    triggers: np.ndarray = field(default_factory=empty_triggers)

    @property
    def t_mid_s(self) -> float:
        return 0.5 * (self.t_start_us + self.t_end_us) * 1e-6

    @property
    def t_end_s(self) -> float:
        return self.t_end_us * 1e-6

    def __len__(self) -> int:
        return len(self.events)
