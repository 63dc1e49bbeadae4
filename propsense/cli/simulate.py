"""``propsense simulate``: a simulated flight log with exact ground truth."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from ..errors import PropsenseError

NAME = "simulate"
HELP = "simulate a flight (target quadrotor, observer, event camera) and write it as a flight log"
DESCRIPTION = """\
Fly a scripted scenario (a rigid-body X500-class target under a cascaded controller, a
near-hovering observer with a downward IMX636-like event camera) and write OUT_DIR:
  events.raw       EVT 3.0 events (target blades, body, ground under ego-motion, sensor noise)
  meta.toml        camera, extrinsics, vehicle, and a [simulation] table (scenario, seed, noise)
  observer.csv     the observer FCU's pose T_world_fcu
  gt_target.csv    target position, velocity, attitude, body rates
  gt_rpm.csv       each motor's speed [rev/min]
  gt_hubs_px.csv   each hub's pixel position (NaN outside the image)
All on the event clock, deterministic for a given seed. `--list` shows the scenarios.
"""


def parse_resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m:
        raise PropsenseError(f"--resolution must be WxH, e.g. 1280x720; got {text!r}")
    return int(m.group(1)), int(m.group(2))


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..sim import NOISE_LEVELS

    p.add_argument("out_dir", metavar="OUT_DIR", type=Path, nargs="?", help="flight-log directory to write")
    p.add_argument("--scenario", default="validation", help="scenario name (default: validation; see --list)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated time [s] (default: 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--resolution", default="1280x720",
                   help="sensor WxH; intrinsics scale with it (default: 1280x720)")
    p.add_argument("--noise", default="paper", choices=list(NOISE_LEVELS),
                   help="sensor noise and wind: none (ideal sensor), low, paper (outdoor flight), high "
                        "(default: paper)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--force", action="store_true", help="overwrite a flight log already in OUT_DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from ..sim import SCENARIOS, simulate

    if args.list:
        width = max(len(n) for n in SCENARIOS)
        for name, sc in SCENARIOS.items():
            print(f"{name:<{width}}  {sc.summary}")
        return 0
    if args.out_dir is None:
        raise PropsenseError("OUT_DIR is required (or --list to see the scenarios)")
    resolution = parse_resolution(args.resolution)
    s = simulate(args.out_dir, scenario=args.scenario, duration_s=args.duration, seed=args.seed,
                 resolution=resolution, noise=args.noise, force=args.force, progress=not args.quiet)
    print(f"{s.path}: {s.scenario}, {s.duration_s:g} s, {s.events:,} events ({s.event_rate / 1e6:.2f} Mev/s of "
          f"flight: target {s.target_events:,}, ground {s.ground_events:,}, noise {s.noise_events:,}); "
          f"RPM {s.rpm_min:.0f}-{s.rpm_max:.0f}; {s.wall_time_s:.1f} s wall ({s.throughput / 1e6:.2f} Mev/s)")
    return 0
