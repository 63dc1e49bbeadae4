"""``propsense info PATH``: format, sensor size, counts and time span of an events file."""

from __future__ import annotations

import json
import sys

NAME = "info"
HELP = "describe an events file: format, sensor, CD/ON/OFF/trigger counts, time span, rate"
DESCRIPTION = """Describe an events file in one streaming pass (any size, bounded memory).

Prints the format, sensor size, CD event count (ON and OFF), external-trigger count
(never counted as CD events), first and last CD timestamp [µs], duration and mean event
rate. With --json, prints exactly one JSON object with the keys
format, width, height, events, on, off, triggers, t_first_us, t_last_us
(t_first_us / t_last_us are null for a file without CD events).

Formats: evt2, evt21, evt3 (Prophesee RAW), dat, aedat4, csv, npy, npz, hdf5,
rosbag (ROS 1 .bag, ROS 2 directory, .db3 or .mcap). See README, "Event formats".
"""


def add_arguments(parser) -> None:
    from propsense.io import FORMATS

    parser.add_argument("path", metavar="PATH", help="events file (a ROS 2 bag may be its directory)")
    parser.add_argument("--format", dest="fmt", choices=sorted(FORMATS), default=None,
                        help="format of PATH (default: detected from magic bytes, header and extension)")
    parser.add_argument("--sensor", metavar="WxH", default=None,
                        help="sensor size, e.g. 1280x720, for files whose header gives none "
                             "(default: from the file; an error when it has none)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(args) -> int:
    from propsense.io import open_events, parse_sensor, summarize

    sensor = parse_sensor(args.sensor) if args.sensor else None
    source = open_events(args.path, args.fmt, sensor)
    summary = _summarize_with_progress(source, quiet=args.json) if sys.stderr.isatty() else summarize(source)
    if args.json:
        print(json.dumps(summary.json_dict()))
        return 0
    rows = [
        ("file", summary.path),
        ("format", summary.format),
        ("sensor", f"{summary.width}x{summary.height}"),
        ("CD events", f"{summary.events:,}"),
        ("  ON", f"{summary.on:,}"),
        ("  OFF", f"{summary.off:,}"),
        ("triggers", f"{summary.triggers:,}"),
        ("first t", "-" if summary.t_first_us is None else f"{summary.t_first_us} us"),
        ("last t", "-" if summary.t_last_us is None else f"{summary.t_last_us} us"),
        ("duration", f"{summary.duration_s:.6f} s"),
        ("mean rate", f"{summary.rate_ev_per_s / 1e6:.3f} Mev/s"),
    ]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0


def _summarize_with_progress(source, quiet: bool):
    """Same as :func:`propsense.io.summarize`, with a rich progress bar on stderr."""
    from rich.progress import BarColumn, Progress, TextColumn

    from propsense.io.summary import summarize_source

    class Counted:
        def __init__(self, inner, progress, task):
            self.inner, self.progress, self.task = inner, progress, task
            self.path, self.format, self.sensor = inner.path, inner.format, inner.sensor

        def batches(self):
            for ev, tr in self.inner.batches():
                self.progress.update(self.task, advance=len(ev))
                yield ev, tr

    with Progress(TextColumn("reading"), BarColumn(bar_width=None), TextColumn("{task.completed:,} events"),
                  transient=True, disable=quiet) as progress:
        task = progress.add_task("read", total=None)
        return summarize_source(Counted(source, progress, task))
