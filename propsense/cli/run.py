"""``propsense run``: frontend (or its saved outputs) then the estimators."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import PropsenseError
from ..estimation import BACKENDS, backend_file_stem, noise_params_from_items
from ..flightlog import FlightLog, prepare_output_dir

NAME = "run"
HELP = "estimate position, velocity, roll and pitch over a flight log"
DESCRIPTION = """\
Run the frontend on LOG_DIR (or reuse its outputs from --frontend-dir), then one or all
estimator back-ends, writing into --out:
  estimates_<backend>.csv   t_s, px, py, pz [m], vx, vy, vz [m/s], roll_deg, pitch_deg,
                            each with a 1-sigma column (px_sigma, ...), and flag
  estimates_<backend>.tum   TUM trajectory (t x y z qx qy qz qw, yaw set to 0) for evo
  frontend_<detector>/      the frontend outputs used (rpm.csv, detections.csv, measurements.csv)
  estimator_params.json     the noise parameters and the lag the back-ends used
Back-ends: kf (the paper's coupled Kalman filters, causal RPM), fixed-lag (iSAM2 fixed-lag
smoother, causal RPM; written values are smoothed), batch (whole-log smoothing,
centre-stamped RPM). File names use fixed_lag for fixed-lag.
The estimators' noise parameters (factors.NoiseParams, the same for every back-end; README,
"Estimators") take --noise-param NAME=VALUE, e.g. --noise-param q_vel=0.01 (repeatable).
"""


def add_noise_param_argument(p: argparse.ArgumentParser) -> None:
    """``--noise-param NAME=VALUE`` (repeatable), for ``run`` and ``eval``; parsed by
    :func:`propsense.estimation.noise_params_from_items`."""
    p.add_argument("--noise-param", action="append", default=[], metavar="NAME=VALUE",
                   help="set one of the estimators' noise parameters (factors.NoiseParams; an unknown NAME lists "
                        "them all), e.g. --noise-param q_vel=0.01 (repeatable)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log_dir", metavar="LOG_DIR", type=Path, help="flight-log directory (holds meta.toml)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--backend", default="all", choices=list(BACKENDS) + ["all"], help="estimator back-end (default: all)")
    p.add_argument("--lag", type=float, default=1.0, help="fixed-lag smoother window [s] (default: 1.0)")
    p.add_argument("--detector", default="cc", choices=["cc", "hdbscan"], help="propeller detector (default: cc)")
    p.add_argument("--frontend-dir", type=Path, default=None,
                   help="reuse frontend outputs from this directory instead of running the frontend")
    add_noise_param_argument(p)
    p.add_argument("--force", action="store_true", help="overwrite estimates already in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from ..jobs import ensure_frontend, frontend_dir, run_estimators

    if not args.lag > 0:
        raise PropsenseError(f"--lag must be > 0 seconds, got {args.lag}")
    noise = noise_params_from_items(args.noise_param)
    log = FlightLog(args.log_dir)
    backends = BACKENDS if args.backend == "all" else (args.backend,)
    out = prepare_output_dir(args.out, args.force, tuple(f"estimates_{backend_file_stem(b)}.csv" for b in backends))
    if args.frontend_dir is not None:
        fe_dir = args.frontend_dir
    else:
        fe_dir = frontend_dir(out, args.detector)
        ensure_frontend(log, fe_dir, args.detector, reuse=not args.force, progress=not args.quiet)
    timing = run_estimators(log, fe_dir, out, backends, args.lag, progress=not args.quiet, noise=noise)
    for b in backends:
        stem = backend_file_stem(b)
        print(f"{b:>9}: {out / f'estimates_{stem}.csv'}  ({timing[f'{stem}_s']:.2f} s)")
    return 0
