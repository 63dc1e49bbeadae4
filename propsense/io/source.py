"""The reader interface every format implements, and the checks every reader shares.

An :class:`EventSource` is an opened events file: its ``path``, ``format`` name and
``sensor`` size are known on opening (or opening fails with a one-line
:class:`~propsense.errors.FormatError`), and :meth:`EventSource.batches` streams the file as
``(events, triggers)`` pairs of bounded size, in time order. The base class checks every
batch: timestamps non-decreasing (within and across batches, events and triggers
separately) and coordinates inside the sensor; a file that breaks either raises a
FormatError naming the file and the position, instead of passing garbage downstream.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..events import SensorSize
from .evt_codec import first_bad_event

# Upper bound on the events of one batch (16 bytes each: 32 MiB).
BATCH_EVENTS = 1 << 21

# Sensor sizes of known Prophesee HAL plugins, for RAW files whose header has no geometry.
PLUGIN_SENSORS: dict[str, SensorSize] = {
    "hal_plugin_gen3_fx3": SensorSize(640, 480),
    "hal_plugin_gen31_fx3": SensorSize(640, 480),
    "hal_plugin_gen31_evk2": SensorSize(640, 480),
    "hal_plugin_gen31_evk3": SensorSize(640, 480),
    "hal_plugin_gen4_fx3": SensorSize(1280, 720),
    "hal_plugin_gen4_evk2": SensorSize(1280, 720),
    "hal_plugin_gen41_evk2": SensorSize(1280, 720),
    "hal_plugin_gen41_evk3": SensorSize(1280, 720),
    "hal_plugin_imx636_evk3": SensorSize(1280, 720),
    "hal_plugin_imx636_evk4": SensorSize(1280, 720),
    "hal_plugin_imx636_evk5": SensorSize(1280, 720),
    "hal_plugin_imx646_evk4": SensorSize(1280, 720),
    "hal_plugin_imx8_evk4": SensorSize(1280, 720),
    "hal_plugin_genx320_evk3": SensorSize(320, 320),
    "hal_plugin_genx320mp_evk3": SensorSize(320, 320),
}

_SENSOR_RE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_sensor(text: str) -> SensorSize:
    """``"1280x720"`` -> SensorSize(1280, 720); FormatError on anything else."""
    m = _SENSOR_RE.match(str(text))
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise FormatError(f"sensor size {text!r} is not WIDTHxHEIGHT with positive integers (e.g. 1280x720)")
    return SensorSize(int(m.group(1)), int(m.group(2)))


def no_geometry_error(path: Path, where: str) -> FormatError:
    return FormatError(f"{where} gives no sensor size; pass it with --sensor WIDTHxHEIGHT (e.g. --sensor 1280x720)", path)


def resolve_sensor(path: Path, geometry: SensorSize | None, sensor: SensorSize | None, where: str,
                   says: str = "the file says") -> SensorSize:
    """The sensor size of a file: its own ``geometry`` if it has one, else the user's ``--sensor``.

    Both given and different is an error (never a silent choice); neither is an error naming
    ``where`` the size was looked for.
    """
    if geometry is not None and sensor is not None and sensor != geometry:
        raise FormatError(f"{says} the sensor is {geometry} but {sensor} was given; drop --sensor or fix it", path)
    if geometry is None and sensor is None:
        raise no_geometry_error(path, where)
    return geometry or sensor


class EventSource:
    """An events file opened for streaming; subclasses implement :meth:`_batches`."""

    format: str = ""

    def __init__(self, path: str | Path, sensor: SensorSize):
        self.path = Path(path)
        self.sensor = sensor

    def _batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:  # pragma: no cover - abstract
        raise NotImplementedError

    def batches(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``(events, triggers)`` in time order, each at most a few million rows, checked."""
        last_t = np.iinfo(np.int64).min
        last_trig_t = np.iinfo(np.int64).min
        seen = 0
        seen_trig = 0
        w, h = self.sensor.width, self.sensor.height
        for events, triggers in self._batches():
            if len(events):
                i, why = first_bad_event(events["t"], events["x"], events["y"], last_t, w, h)
                if why == 1:
                    before = int(last_t) if i == 0 else int(events["t"][i - 1])
                    raise self.order_error(seen + i, before, int(events["t"][i]))
                if why == 2:
                    e = events[i]
                    raise FormatError(
                        f"event {seen + i} at x={e['x']}, y={e['y']} lies outside the sensor {self.sensor}; "
                        "the file is corrupt or the sensor size is wrong (set it with --sensor WIDTHxHEIGHT)",
                        self.path,
                    )
                last_t = events["t"][-1]
                seen += len(events)
            if len(triggers):
                tt = triggers["t"]
                if tt[0] < last_trig_t or (len(tt) > 1 and (np.diff(tt) < 0).any()):
                    k = 0 if tt[0] < last_trig_t else int(np.argmax(np.diff(tt) < 0)) + 1
                    raise FormatError(
                        f"trigger timestamps decrease at trigger {seen_trig + k}; the file is corrupt", self.path
                    )
                last_trig_t = tt[-1]
                seen_trig += len(triggers)
            yield events, triggers

    def order_error(self, index: int, t_before: int, t_after: int) -> FormatError:
        return FormatError(
            f"timestamps decrease at event {index} ({t_before} us then {t_after} us); "
            "events must be in time order (the file is corrupt or unsorted)",
            self.path,
        )

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.format} {self.sensor} {self.path}>"


def trimmed(buffer: np.ndarray, n: int) -> np.ndarray:
    """``buffer[:n]``, copied when it would keep a mostly empty decode buffer alive
    (a consumer that holds on to batches or chunks should not pin 32 MB per batch)."""
    return buffer[:n].copy() if n < len(buffer) // 2 else buffer[:n]


def polarity_from(values: np.ndarray, path, first_index: int = 0) -> np.ndarray:
    """Polarity as uint8 1/0 from 0/1, -1/+1 or bool values; anything else is an error
    (a cast would silently turn -1 into 255)."""
    values = np.asarray(values)
    if values.dtype == np.bool_:
        return values.view(np.uint8)
    if len(values) and (values.min() < -1 or values.max() > 1):
        bad = int(np.flatnonzero((values < -1) | (values > 1))[0])
        raise FormatError(f"event {first_index + bad} has polarity {values[bad]}; expected 0/1 or -1/+1", path)
    return (values > 0).astype(np.uint8)
