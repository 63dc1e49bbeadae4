"""``propsense eval``: run everything on logs with ground truth and write the report."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import PropsenseError
from ..estimation import BACKENDS, noise_params_from_items
from ..flightlog import FlightLog, prepare_output_dir
from .run import add_noise_param_argument

NAME = "eval"
HELP = "evaluate propsense against ground truth on one or more flight logs"
DESCRIPTION = """\
For every LOG_DIR (each must carry gt_target.csv and gt_rpm.csv): run the frontend with
each detector and every estimator back-end, compare with ground truth using the paper's
conventions (first 300 ms excluded, ground truth interpolated to estimate times, windowed
error in 1 s bins) and write into --out:
  report.md        the paper's Tables I-III (ours beside the paper's), recall vs distance,
                   timing per stage, and the figures
  summary.json     the machine-readable results (contract in README)
  figures/*.png    RPM vs truth, error histograms, windowed error, state error bands,
                   3-D trajectories, recall vs distance
  video.mp4        annotated event frames (skip with --no-video)
  runs/<log>/      every intermediate output (frontend CSVs, estimates, timing)
A log named 'validation' is reported but kept out of the aggregate (it is the tuning set).
The estimators' noise parameters take --noise-param NAME=VALUE (as propsense run); each run
directory's estimator_params.json records the ones used.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log_dirs", metavar="LOG_DIR", type=Path, nargs="+", help="flight-log directories with ground truth")
    p.add_argument("--out", type=Path, required=True, help="report directory")
    p.add_argument("--jobs", type=int, default=1, help="logs processed in parallel processes (default: 1)")
    p.add_argument("--lag", type=float, default=1.0, help="fixed-lag smoother window [s] (default: 1.0)")
    p.add_argument("--detectors", default="cc,hdbscan", help="comma-separated detectors (default: cc,hdbscan)")
    p.add_argument("--backends", default=",".join(BACKENDS), help=f"comma-separated back-ends (default: {','.join(BACKENDS)})")
    add_noise_param_argument(p)
    p.add_argument("--no-video", action="store_true", help="do not write the annotated MP4")
    p.add_argument("--reuse", action="store_true", help="reuse frontend outputs already under --out/runs")
    p.add_argument("--force", action="store_true", help="overwrite a report already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def parse_list(text: str, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in items if s not in allowed]
    if bad or not items:
        raise PropsenseError(f"unknown {what} '{bad[0] if bad else text}'; choose from {', '.join(allowed)}")
    return items


def evaluate_and_report(log_dirs, out: Path, detectors, backends, lag_s, jobs, video, reuse, progress, console=None,
                        noise=None):
    """Process the logs (the estimators with the noise parameters ``noise``; None: the defaults),
    evaluate each against its ground truth, write and print the report."""
    import eval as evaluation

    from ..jobs import process_logs

    runs = process_logs(log_dirs, out / "runs", detectors, backends, lag_s, jobs=jobs, reuse=reuse, progress=progress,
                        noise=noise)
    results = [evaluation.evaluate_sequence(r.log_dir, r.seq_dir) for r in runs]
    paths = evaluation.write_report(results, out, video=video)
    if console is not None:
        evaluation.print_tables(results, console)
    return results, paths


def run(args) -> int:
    from rich.console import Console

    from ..jobs import DETECTORS

    if args.jobs < 1:
        raise PropsenseError(f"--jobs must be >= 1, got {args.jobs}")
    if not args.lag > 0:
        raise PropsenseError(f"--lag must be > 0 seconds, got {args.lag}")
    detectors = parse_list(args.detectors, DETECTORS, "detector")
    backends = parse_list(args.backends, BACKENDS, "backend")
    noise = noise_params_from_items(args.noise_param)
    for d in args.log_dirs:
        FlightLog(d).require_ground_truth()
    out = prepare_output_dir(args.out, args.force or args.reuse, ("summary.json", "report.md"))
    console = Console()
    _, paths = evaluate_and_report(
        args.log_dirs, out, detectors, backends, args.lag, args.jobs, not args.no_video, args.reuse,
        progress=not args.quiet, console=console, noise=noise,
    )
    console.print(f"report: {out / 'report.md'}")
    return 0
