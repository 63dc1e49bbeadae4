"""iniVation AEDAT 4 files, decoded by faery (exact on AEDAT 4 per findings.md).

faery yields the container's packets one at a time; CD events come from the first
``events`` track, whose dimensions give the sensor size. The ``triggers`` track, when
present, becomes trigger records: external-signal edges (dv TriggerType 1 rising, 2 falling,
3 pulse) on channel 0, external-generator edges (4 rising, 5 falling) on channel 1; the other
trigger types (timestamp reset, APS frame/exposure marks) are not external triggers and
are left out.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numba
import numpy as np

from ..errors import FormatError
from ..events import EVENT_DTYPE, TRIGGER_DTYPE, SensorSize
from .source import BATCH_EVENTS, EventSource, trimmed

# dv TriggerType -> (channel id, edge p)
_TRIGGER_TYPES = {1: (0, 1), 2: (0, 0), 3: (0, 1), 4: (1, 1), 5: (1, 0)}


def _decoder(path: Path):
    from faery.extension import aedat

    try:
        return aedat.Decoder(path=path)
    except Exception as exc:  # faery raises plain Exceptions for bad files
        raise FormatError(f"not a readable AEDAT 4 file ({str(exc).splitlines()[0]})", path) from None


class Aedat4Source(EventSource):
    format = "aedat4"

    def __init__(self, path: str | Path, sensor: SensorSize | None = None):
        path = Path(path)
        with _decoder(path) as d:
            tracks = list(d.tracks())
        ev_tracks = [t for t in tracks if t.data_type == "events"]
        if not ev_tracks:
            raise FormatError("the AEDAT 4 file holds no event track", path)
        self.track_id = ev_tracks[0].id
        self.trigger_track_ids = {t.id for t in tracks if t.data_type == "triggers"}
        dims = ev_tracks[0].dimensions
        geometry = SensorSize(int(dims[0]), int(dims[1])) if dims else None
        if geometry is not None and sensor is not None and geometry != sensor:
            raise FormatError(f"the file says the sensor is {geometry} but {sensor} was given; drop --sensor or fix it", path)
        super().__init__(path, geometry or sensor)

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        ev = np.empty(BATCH_EVENTS, EVENT_DTYPE)
        n = 0
        triggers: list[np.ndarray] = []
        try:
            with _decoder(self.path) as d:
                for track, packet in d:
                    if track.id == self.track_id and len(packet):
                        if n + len(packet) > len(ev):
                            yield self._flush(ev[:n], triggers, final=False)
                            ev = np.empty(max(BATCH_EVENTS, len(packet)), EVENT_DTYPE)
                            n = 0
                        _copy_packet(packet["t"], packet["x"], packet["y"], packet["on"],
                                     ev["t"], ev["x"], ev["y"], ev["p"], n)
                        n += len(packet)
                    elif track.id in self.trigger_track_ids and len(packet):
                        triggers.append(_triggers_from(packet))
                yield self._flush(trimmed(ev, n), triggers, final=True)
        except FormatError:
            raise
        except Exception as exc:
            raise FormatError(f"corrupt or truncated AEDAT 4 file ({str(exc).splitlines()[0]})", self.path) from None

    @staticmethod
    def _flush(ev, triggers, final):
        tr = np.concatenate(triggers) if triggers else np.zeros(0, TRIGGER_DTYPE)
        triggers.clear()
        if not final and len(ev) and len(tr):
            k = int(np.searchsorted(tr["t"], ev["t"][-1], side="right"))
            triggers.append(tr[k:])
            tr = tr[:k]
        return ev, tr


@numba.njit(cache=True, nogil=True)
def _copy_packet(t, x, y, on, ev_t, ev_x, ev_y, ev_p, offset):
    """One faery packet into the batch at ``offset`` (one pass, no temporaries)."""
    for i in range(t.shape[0]):
        ev_t[offset + i] = t[i]
        ev_x[offset + i] = x[i]
        ev_y[offset + i] = y[i]
        ev_p[offset + i] = 1 if on[i] else 0


def _triggers_from(packet: np.ndarray) -> np.ndarray:
    kinds = packet["source"].astype(np.int64)
    keep = np.isin(kinds, list(_TRIGGER_TYPES))
    out = np.empty(int(keep.sum()), TRIGGER_DTYPE)
    out["t"] = packet["t"][keep]
    lut_id = np.zeros(16, np.uint8)
    lut_p = np.zeros(16, np.uint8)
    for k, (i, p) in _TRIGGER_TYPES.items():
        lut_id[k], lut_p[k] = i, p
    out["id"] = lut_id[kinds[keep]]
    out["p"] = lut_p[kinds[keep]]
    return out
