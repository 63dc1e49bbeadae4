"""``propsense demo``: the main job on built-in simulated flights, end to end."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..errors import PropsenseError
from ..estimation import BACKENDS

NAME = "demo"
HELP = "simulate the validation and five test flights, run everything, print and write the report"
DESCRIPTION = """\
Simulates the 'validation' scenario and the five test scenarios with exact ground truth,
runs the frontend with both detectors (CC and HDBSCAN) and all three estimator back-ends
(kf, fixed-lag, batch), prints the paper's tables with ours beside theirs, and writes the
full report (report.md, summary.json, figures, video) to --out.
  OUT/logs/<scenario>/   the simulated flight logs (propsense's flight-log format)
  OUT/runs/<scenario>/   frontend outputs and estimates
  OUT/report.md, OUT/summary.json, OUT/figures/, OUT/video.mp4
Re-running reuses logs already simulated with the same settings; --force starts afresh.
"""

TEST_SCENARIOS = ("hover_gusts", "lateral_sweep", "aggressive_lateral", "climb_descent", "yaw_turns")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("propsense-demo"), help="output directory (default: ./propsense-demo)")
    p.add_argument("--full", action="store_true", help="60 s flights instead of 20 s")
    p.add_argument("--duration", type=float, default=None, help="flight duration [s], overrides --full")
    p.add_argument("--resolution", default="640x360",
                   help="sensor resolution WxH; intrinsics scale with it (default: 640x360, half the IMX636's "
                        "1280x720, so the default demo finishes in minutes; use 1280x720 for the full sensor)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default: 0)")
    p.add_argument("--jobs", type=int, default=2, help="logs processed in parallel (default: 2)")
    p.add_argument("--scenarios", default=None, help="comma-separated subset of scenarios (default: validation and all five tests)")
    p.add_argument("--no-video", action="store_true", help="do not write the annotated MP4")
    p.add_argument("--force", action="store_true", help="re-simulate and overwrite everything in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise PropsenseError(f"--resolution must look like 1280x720, got '{text}'") from None
    if w < 64 or h < 64:
        raise PropsenseError(f"--resolution must be at least 64x64, got '{text}'")
    return w, h


def run(args) -> int:
    import json

    from rich.console import Console

    from ..jobs import DETECTORS
    from ..sim import get_scenario, simulate
    from .eval import evaluate_and_report

    console = Console()
    duration = args.duration if args.duration is not None else (60.0 if args.full else 20.0)
    if not duration > 0:
        raise PropsenseError(f"--duration must be > 0 seconds, got {duration}")
    if args.jobs < 1:
        raise PropsenseError(f"--jobs must be >= 1, got {args.jobs}")
    resolution = parse_resolution(args.resolution)
    scenarios = ("validation",) + TEST_SCENARIOS
    if args.scenarios:
        scenarios = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    for name in scenarios:  # an unknown name is refused before anything is written
        get_scenario(name)
    out = args.out
    if out.exists() and not out.is_dir():
        raise PropsenseError("exists and is not a directory", out)
    foreign = [f for f in ("report.md", "summary.json", "meta.toml") if (out / f).exists()]
    if foreign and not (out / "demo_settings.json").is_file() and not args.force:
        raise PropsenseError(f"already holds {foreign[0]} not written by propsense demo; choose another --out or pass --force", out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"duration_s": duration, "resolution": list(resolution), "seed": args.seed}
    settings_path = out / "demo_settings.json"
    same = settings_path.is_file() and json.loads(settings_path.read_text()) == settings and not args.force
    start = time.perf_counter()
    log_dirs = []
    for i, name in enumerate(scenarios):
        log_dir = out / "logs" / name
        log_dirs.append(log_dir)
        if same and (log_dir / "meta.toml").is_file():
            console.print(f"[{i + 1}/{len(scenarios)}] {name}: reusing {log_dir}")
            continue
        console.print(f"[{i + 1}/{len(scenarios)}] simulating {name} ({duration:g} s, {resolution[0]}x{resolution[1]})")
        simulate(log_dir, scenario=name, duration_s=duration, seed=args.seed + i, resolution=resolution,
                 force=True, progress=not args.quiet)
    settings_path.write_text(json.dumps(settings))
    console.print(f"running frontend ({', '.join(DETECTORS)}) and estimators ({', '.join(BACKENDS)}) on {len(log_dirs)} logs")
    evaluate_and_report(
        log_dirs, out, DETECTORS, BACKENDS, 1.0, args.jobs, not args.no_video, reuse=False,
        progress=not args.quiet, console=console,
    )
    console.print(f"done in {time.perf_counter() - start:.0f} s; report: {out / 'report.md'}")
    return 0
