"""Simulate the named flight sets and run the frontend on each: the logs behind the estimators'
tuning and test figures (README "Estimators", docs/estimators-tuning-log.md).

Usage::

    .venv/bin/python bench/flight_sets.py SET [SET ...] --out DIR [--jobs 2] [--duration 20] [--force]
    .venv/bin/python bench/tune_estimators.py evaluate $(cat DIR/tuning.pairs)

Sets (20 s at 640x360 each, as the README's figures):

* ``tuning``: the seventeen tuning flights, ``validation`` seeds 0 and 100–103,
  ``validation_far`` and ``validation_dash`` seeds 0 and 1, ``validation_gusty`` seeds 0–7;
* ``tuning11``: the eleven of sessions 9–27 (the same with ``validation_gusty`` seeds 0 and 1);
* ``test``: the five test flights ``make demo`` flies (hover_gusts 1, lateral_sweep 2,
  aggressive_lateral 3, climb_descent 4, yaw_turns 5);
* ``held-out``: the fifty held-out test flights, the five test scenarios at seeds 11–20.

Each flight is the README's two commands, ``propsense simulate DIR/logs/NAME_sSEED --scenario
NAME --duration 20 --seed SEED --resolution 640x360`` and ``propsense frontend
DIR/logs/NAME_sSEED --out DIR/fe/NAME_sSEED``, run ``--jobs`` at a time (about 10 s of the two
per flight on a quiet machine). A flight whose frontend output is complete (its timing.json
written) is kept, and one this script began and did not finish (its directories carry the
script's mark) is made again, so an interrupted run resumes where it stopped. A directory it did
not make and that holds no finished flight, or a flight made with another duration (its
meta.toml), is refused unless ``--force`` (which lets both commands overwrite it). Writes
``DIR/SET.pairs``, the ``LOG FE_DIR`` pairs of the set in order (absolute paths), for
``tune_estimators.py`` and ``nees_spread.py``; an existing pairs file that says otherwise is
kept unless ``--force``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from propsense.config import load_meta  # noqa: E402
from propsense.errors import PropsenseError, run_script  # noqa: E402

RESOLUTION = "640x360"
#: written into each directory this script creates, before its command runs there
MARK = ".made_by_flight_sets"
TEST_SCENARIOS = ("hover_gusts", "lateral_sweep", "aggressive_lateral", "climb_descent", "yaw_turns")


@dataclass(frozen=True)
class Flight:
    scenario: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.scenario}_s{self.seed}"


def _tuning(gusty_seeds: range) -> tuple[Flight, ...]:
    return (tuple(Flight("validation", s) for s in (0, 100, 101, 102, 103))
            + tuple(Flight("validation_far", s) for s in (0, 1))
            + tuple(Flight("validation_gusty", s) for s in gusty_seeds)
            + tuple(Flight("validation_dash", s) for s in (0, 1)))


FLIGHT_SETS: dict[str, tuple[Flight, ...]] = {
    "tuning": _tuning(range(8)),
    "tuning11": _tuning(range(2)),
    "test": tuple(Flight(sc, seed) for seed, sc in enumerate(TEST_SCENARIOS, start=1)),
    "held-out": tuple(Flight(sc, seed) for sc in TEST_SCENARIOS for seed in range(11, 21)),
}


def flight_dirs(out: Path, flight: Flight) -> tuple[Path, Path]:
    """(log directory, frontend output directory) of one flight under ``out``."""
    return out / "logs" / flight.name, out / "fe" / flight.name


def is_complete(out: Path, flight: Flight) -> bool:
    """The frontend wrote its timing.json, its last file: the flight is done."""
    return (flight_dirs(out, flight)[1] / "timing.json").is_file()


def made_otherwise(out: Path, flight: Flight, duration_s: float) -> str | None:
    """What differs between a made flight's log (its meta.toml ``[simulation]``) and the flight
    asked for, or None when it is the same (scenario, seed, duration, resolution)."""
    try:
        sim = load_meta(flight_dirs(out, flight)[0]).extra.get("simulation", {})
    except (OSError, PropsenseError) as exc:
        return f"a meta.toml that does not read ({exc})"
    want = {"scenario": flight.scenario, "seed": flight.seed, "duration_s": duration_s,
            "resolution": [int(x) for x in RESOLUTION.split("x")]}
    for key, value in want.items():
        if sim.get(key) != value:
            return f"{key} {sim.get(key)!r}, not {value!r}"
    return None


def commands(out: Path, flight: Flight, duration_s: float, force: bool) -> list[list[str]]:
    """The simulate and frontend command lines of one flight."""
    log, fe = flight_dirs(out, flight)
    extra = ["--force"] if force else []
    propsense = [sys.executable, "-m", "propsense"]
    return [
        propsense + ["simulate", str(log), "--scenario", flight.scenario, "--duration", repr(float(duration_s)),
                     "--seed", str(flight.seed), "--resolution", RESOLUTION, "--quiet"] + extra,
        propsense + ["frontend", str(log), "--out", str(fe), "--quiet"] + extra,
    ]


def ours_unfinished(out: Path, flight: Flight) -> bool:
    """Every existing directory of the flight carries :data:`MARK`: this script began it."""
    present = [d for d in flight_dirs(out, flight) if d.exists()]
    return bool(present) and all((d / MARK).is_file() for d in present)


def make_flight(out: Path, flight: Flight, duration_s: float, force: bool) -> float:
    """Simulate one flight and run the frontend on it; the wall time [s]. A command that fails
    raises :class:`PropsenseError` with the last line it wrote to stderr. ``force`` lets both
    commands overwrite what the directories hold."""
    start = time.perf_counter()
    for d in flight_dirs(out, flight):
        if not d.exists():
            d.mkdir(parents=True)
            (d / MARK).write_text("made by bench/flight_sets.py\n")
    for cmd in commands(out, flight, duration_s, force):
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            lines = (done.stderr or done.stdout).strip().splitlines()
            raise PropsenseError(f"{flight.name}: `{' '.join(cmd[2:4])}` failed: {lines[-1] if lines else 'no message'}")
    return time.perf_counter() - start


def write_pairs(out: Path, set_name: str, force: bool) -> Path:
    """``out/SET.pairs``: every flight's log and frontend directory (absolute), one pair per
    line. An existing file with other content is refused unless ``force``."""
    path = out / f"{set_name}.pairs"
    root = out.resolve()
    text = "".join(f"{log} {fe}\n" for log, fe in (flight_dirs(root, f) for f in FLIGHT_SETS[set_name]))
    try:
        if path.exists() and path.read_text() != text and not force:
            raise PropsenseError(f"{path} exists and lists other flights: move it, or --force to overwrite it")
        path.write_text(text)
    except OSError as exc:
        raise PropsenseError(f"{path}: cannot write the pairs file ({exc.strerror or exc})") from None
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="flight_sets.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", nargs="+", metavar="SET", help=f"flight sets: {', '.join(FLIGHT_SETS)}")
    ap.add_argument("--out", type=Path, required=True, help="directory for logs/, fe/ and the SET.pairs files")
    ap.add_argument("--jobs", type=int, default=2, help="flights made at once (default: 2, one per core here)")
    ap.add_argument("--duration", type=float, default=20.0,
                    help="seconds per flight (default: 20, as every figure in the README; shorter for a try)")
    ap.add_argument("--force", action="store_true",
                    help="remake flights whose directories this script did not make and hold no finished flight, or "
                         "made with another duration, and overwrite pairs files (overwrites them)")
    args = ap.parse_args(argv)
    unknown = [s for s in args.sets if s not in FLIGHT_SETS]
    if unknown:
        ap.error(f"unknown flight set {unknown[0]!r}; choose from {', '.join(FLIGHT_SETS)}")
    if args.jobs < 1:
        ap.error(f"--jobs must be at least 1, got {args.jobs}")
    if not args.duration > 0:
        ap.error(f"--duration must be positive, got {args.duration:g}")
    if args.out.exists() and not args.out.is_dir():
        raise PropsenseError(f"{args.out} is a file, not a directory: give --out a directory")
    out = args.out
    wanted = list(dict.fromkeys(f for s in args.sets for f in FLIGHT_SETS[s]))
    todo = [f for f in wanted if not is_complete(out, f)]
    other = [(f, why) for f in wanted if f not in todo and (why := made_otherwise(out, f, args.duration))]
    ours = {f for f in todo if ours_unfinished(out, f)}
    if not args.force:
        left = [d for f in todo if f not in ours for d in flight_dirs(out, f) if d.exists()]
        if left:
            raise PropsenseError(f"{left[0]} exists but its flight is incomplete (an interrupted run?): "
                                 f"delete it or pass --force to remake it ({len(left)} such directories)")
        if other:
            f, why = other[0]
            raise PropsenseError(f"{flight_dirs(out, f)[0]} was made with {why}: give another --out, or "
                                 f"--force to remake it ({len(other)} such flights)")
    todo += [f for f, _ in other]
    print(f"{len(wanted)} flights, {len(wanted) - len(todo)} already made, {len(todo)} to make "
          f"({args.jobs} at a time)", flush=True)
    failed = []
    pool = ThreadPoolExecutor(max_workers=args.jobs)
    try:
        # this script's own unfinished flights are overwritten without asking: it wrote them
        futures = {pool.submit(make_flight, out, f, args.duration, args.force or f in ours): f for f in todo}
        for k, fut in enumerate(as_completed(futures), start=1):
            try:
                print(f"[{k}/{len(todo)}] {futures[fut].name}: {fut.result():.0f} s", flush=True)
            except Exception as exc:  # one line per failed flight, the others go on
                failed.append(futures[fut])
                print(f"[{k}/{len(todo)}] {exc}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pool.shutdown(wait=False, cancel_futures=True)
        print("flight_sets.py: interrupted; run the same command again to go on", file=sys.stderr)
        return 130
    pool.shutdown()
    if failed:
        print(f"flight_sets.py: {len(failed)} flights failed ({', '.join(f.name for f in failed)}); "
              "no pairs file written", file=sys.stderr)
        return 1
    for s in args.sets:
        print(f"{write_pairs(out, s, args.force)}: {len(FLIGHT_SETS[s])} flights")
    return 0


if __name__ == "__main__":
    run_script(main, "flight_sets.py")
