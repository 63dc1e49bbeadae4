"""One streaming pass over a file: what ``propsense info`` prints."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .source import EventSource


@dataclass
class EventSummary:
    path: str
    format: str
    width: int
    height: int
    events: int  # CD events (triggers never counted here)
    on: int
    off: int
    triggers: int
    t_first_us: int | None  # first / last CD event timestamp; None when there are none
    t_last_us: int | None

    @property
    def duration_s(self) -> float:
        if self.t_first_us is None or self.t_last_us is None:
            return 0.0
        return (self.t_last_us - self.t_first_us) * 1e-6

    @property
    def rate_ev_per_s(self) -> float:
        """Mean CD event rate over the span between the first and last event [events/s]."""
        d = self.duration_s
        return self.events / d if d > 0 else 0.0

    def json_dict(self) -> dict:
        """The keys ``propsense info --json`` prints, in order."""
        d = asdict(self)
        return {k: d[k] for k in ("format", "width", "height", "events", "on", "off", "triggers", "t_first_us", "t_last_us")}


def summarize_source(source: EventSource) -> EventSummary:
    n = on = trig = 0
    t_first = t_last = None
    for events, triggers in source.batches():
        if len(events):
            if t_first is None:
                t_first = int(events["t"][0])
            t_last = int(events["t"][-1])
            n += len(events)
            on += int(np.count_nonzero(events["p"]))
        trig += len(triggers)
    return EventSummary(
        path=str(source.path), format=source.format, width=source.sensor.width, height=source.sensor.height,
        events=n, on=on, off=n - on, triggers=trig, t_first_us=t_first, t_last_us=t_last,
    )
