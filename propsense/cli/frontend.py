"""``propsense frontend``: events of a flight log to per-propeller RPM, detections, measurements."""

from __future__ import annotations

import argparse
import logging
from dataclasses import fields
from pathlib import Path

from ..config import split_assignment
from ..errors import ConfigError, PropsenseError
from ..flightlog import FlightLog, prepare_output_dir

NAME = "frontend"
HELP = "per-propeller RPM, detections and measurements from a flight log's events"
DESCRIPTION = """\
Stream LOG_DIR's events chunk by chunk through the noise filter, the propeller detector,
the tracker (IDs 1-4 from the top-right quadrant, anticlockwise) and the per-propeller FFT,
writing into --out:
  rpm.csv           t_s, t_avail_s, prop_id, u_px, v_px, rpm_raw, rpm, rpm_sigma, valid,
                    rpm_raw_sigma (t_s = centre of the FFT window the estimate describes;
                    t_avail_s = its end, when the estimate exists online; rpm = Kalman-filtered;
                    rpm_raw_sigma = 1 sigma of rpm_raw from its spectral peak's height)
  detections.csv    t_s, prop_id, centre, ellipse, area, event count, bounding box, valid
                    (valid 0 when the propeller was only predicted in that chunk)
  measurements.csv  position and body z-axis per chunk (when the geometry stage is present)
  timing.json       events, duration and processing time per stage
Ground truth is never read. Every parameter of frontend.FrontendConfig can be set with
--param NAME=VALUE (see README, section "frontend"), and every numeric or on/off option of
frontend.measure.Measurer (the geometry stage) with --measure-param NAME=VALUE, e.g.
--measure-param span_blend_weight=0 (the PnP range alone, no far-range blend with the span) or
--measure-param span_blend_depths_m=6,7 (a pair: two numbers, comma-separated).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log_dir", metavar="LOG_DIR", type=Path, help="flight-log directory (holds meta.toml)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--detector", default="cc", choices=["cc", "hdbscan"],
                   help="propeller detector: connected components or HDBSCAN (default: cc)")
    p.add_argument("--chunk-ms", type=float, default=10.0, help="chunk (event-frame) length [ms] (default: 10)")
    p.add_argument("--rpm-method", default="refined", choices=["refined", "paper"],
                   help="paper: one sub-quadrant, Hann FFT, parabolic peak; refined: also detrending, x8 "
                        "zero-padding, parabola on the log-magnitude, harmonic check (default: refined)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set any FrontendConfig parameter, e.g. --param rpm_window_ms=80 (repeatable)")
    p.add_argument("--measure-param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a numeric or on/off option of the geometry stage (frontend.measure.Measurer), e.g. "
                        "--measure-param span_blend_weight=0 (repeatable)")
    p.add_argument("--position", default="pnp", choices=["span", "pnp"],
                   help="measured position: span (the paper's Z = f D / d from the hubs' image diagonal) or "
                        "pnp (planar PnP on the four hubs, corrects the span's foreshortening under tilt) "
                        "(default: pnp)")
    p.add_argument("--bz", default="main", choices=["main", "fused"],
                   help="measured body z-axis: main (the propeller with the most events, as the paper) or "
                        "fused (information-weighted over every fully seen propeller) (default: main)")
    p.add_argument("--no-measurements", action="store_true", help="skip measurements.csv (geometry stage)")
    p.add_argument("--force", action="store_true", help="overwrite an output directory that already holds rpm.csv")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _config_from_args(args):
    from frontend import FrontendConfig

    types = {f.name: f.type for f in fields(FrontendConfig)}
    values = {"detector": args.detector, "rpm_method": args.rpm_method}
    if args.rpm_method == "paper":
        values["rpm_roi"] = "outer_quadrant"  # the paper's one sub-quadrant (overridable by --param)
    for item in args.param:
        name, text = split_assignment(item, types, "--param")
        kind = types[name] if isinstance(types[name], str) else types[name].__name__
        try:
            values[name] = int(text) if kind == "int" else float(text) if kind == "float" else text
        except ValueError:
            raise ConfigError(f"--param {name}: {text!r} is not a valid {kind}") from None
    return FrontendConfig(**values)


def _measurer_options_from_args(items: list[str]) -> dict:
    """``--measure-param NAME=VALUE`` items as Measurer keyword arguments, each converted to the
    type of that option's default (a number, true/false, or comma-separated numbers for a pair)."""
    import inspect

    from frontend.measure import Measurer

    defaults = {name: prm.default for name, prm in inspect.signature(Measurer.__init__).parameters.items()
                if isinstance(prm.default, (bool, int, float, tuple))}
    out = {}
    for item in items:
        name, text = split_assignment(item, defaults, "--measure-param")
        default = defaults[name]
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[name] = text.lower() in ("true", "1")
            elif isinstance(default, tuple):
                parts = tuple(float(v) for v in text.split(","))
                if len(parts) != len(default):
                    raise ValueError
                out[name] = parts
            else:
                out[name] = float(text) if isinstance(default, float) else int(text)
        except ValueError:
            kind = ("true or false" if isinstance(default, bool) else f"{len(default)} comma-separated numbers"
                    if isinstance(default, tuple) else type(default).__name__)
            raise ConfigError(f"--measure-param {name}: {text!r} is not {kind}") from None
    return out


def run(args) -> int:
    import json

    from ..pipeline import run_frontend

    if not args.chunk_ms > 0:
        raise PropsenseError(f"--chunk-ms must be > 0, got {args.chunk_ms}")
    chunk_us = int(round(args.chunk_ms * 1000))
    config = _config_from_args(args)
    measurer_options = _measurer_options_from_args(args.measure_param)
    if chunk_us % config.rpm_bin_us:
        raise ConfigError(f"--chunk-ms {args.chunk_ms} must be a multiple of rpm_bin_us ({config.rpm_bin_us} µs)")
    log = FlightLog(args.log_dir)
    if measurer_options and not args.no_measurements:
        from ..pipeline import make_measurer

        make_measurer(log, args.position, args.bz, measurer_options)  # an option out of range fails here, before --out
    out = prepare_output_dir(args.out, args.force, ("rpm.csv",))
    logging.basicConfig(format="propsense frontend: warning: %(message)s", level=logging.WARNING)
    result = run_frontend(log, out, config, progress=not args.quiet, chunk_us=chunk_us,
                          measure=not args.no_measurements, position_method=args.position, bz_method=args.bz,
                          measurer_options=measurer_options)
    timing = result.timing_dict()
    (out / "timing.json").write_text(json.dumps(timing, indent=2))
    print(f"{result.n_events} events in {result.duration_s:.2f} s of log, {result.n_chunks} chunks; "
          f"frontend {result.frontend_s:.2f} s (events->RPM {result.mev_per_s:.1f} Mev/s; stages: "
          + ", ".join(f"{k} {v:.2f} s" for k, v in result.stages_s.items()) + ")")
    print(f"rpm.csv: {result.n_rpm_rows} rows ({result.n_rpm_valid} valid), stamped at the FFT window centre, "
          f"latency {result.latency_s * 1000:.0f} ms")
    print(f"detections.csv: {result.n_detection_rows} rows"
          + (f"; measurements.csv: {result.n_measurements} rows" if result.measurements_path else ""))
    return 0
