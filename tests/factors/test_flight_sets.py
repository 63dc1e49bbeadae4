"""bench/flight_sets.py: the named flight sets behind the estimators' figures, made resumably."""

from __future__ import annotations

import dataclasses
import sys
import threading
from pathlib import Path

import pytest

from propsense.config import load_meta, write_meta
from propsense.errors import PropsenseError

sys.path.insert(0, str(Path(__file__).parent))
import bench_script  # noqa: E402

fs = bench_script.load("flight_sets")


@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    """One real 0.3 s flight made through both commands: (out directory, flight)."""
    out, flight = tmp_path_factory.mktemp("flights"), fs.Flight("validation", 0)
    assert fs.make_flight(out, flight, 0.3, force=False) > 0
    return out, flight


def test_the_sets_are_the_flights_the_readme_names():
    sets = fs.FLIGHT_SETS
    tuning = {(f.scenario, f.seed) for f in sets["tuning"]}
    assert len(sets["tuning"]) == len(tuning) == 17
    assert {s for sc, s in tuning if sc == "validation"} == {0, 100, 101, 102, 103}
    assert {s for sc, s in tuning if sc == "validation_gusty"} == set(range(8))
    assert {s for sc, s in tuning if sc in ("validation_far", "validation_dash")} == {0, 1}
    assert set(sets["tuning11"]) < set(sets["tuning"]) and len(sets["tuning11"]) == 11
    assert [(f.scenario, f.seed) for f in sets["test"]] == [
        ("hover_gusts", 1), ("lateral_sweep", 2), ("aggressive_lateral", 3), ("climb_descent", 4), ("yaw_turns", 5)]
    held = {(f.scenario, f.seed) for f in sets["held-out"]}
    assert len(held) == 50 and {s for _, s in held} == set(range(11, 21))
    assert not held & {(f.scenario, f.seed) for f in sets["test"]}  # held out from the test flights too


def test_made_flights_are_kept_and_the_pairs_written(tmp_path, monkeypatch, capsys, short_flight):
    for f in fs.FLIGHT_SETS["test"]:
        fe = fs.flight_dirs(tmp_path, f)[1]
        fe.mkdir(parents=True)
        (fe / "timing.json").write_text("{}")

    def no_command(*args, **kwargs):
        raise AssertionError("a made flight was made again")

    monkeypatch.setattr(fs.subprocess, "run", no_command)
    meta = load_meta(fs.flight_dirs(*short_flight)[0])  # a real log's, its [simulation] told per flight
    for f in fs.FLIGHT_SETS["test"]:
        log = fs.flight_dirs(tmp_path, f)[0]
        log.mkdir(parents=True)
        sim = {**meta.extra["simulation"], "scenario": f.scenario, "seed": f.seed, "duration_s": 20.0}
        write_meta(dataclasses.replace(meta, extra={**meta.extra, "simulation": sim}), log / "meta.toml")
    assert fs.main(["test", "--out", str(tmp_path)]) == 0
    lines = (tmp_path / "test.pairs").read_text().splitlines()
    root = tmp_path.resolve()
    assert lines == [f"{root}/logs/{f.name} {root}/fe/{f.name}" for f in fs.FLIGHT_SETS["test"]]
    assert "0 to make" in capsys.readouterr().out
    # made at another duration: not taken for the 20 s flight
    with pytest.raises(PropsenseError, match=r"hover_gusts_s1 was made with duration_s 20.0, not 5.0.*--force"):
        fs.main(["test", "--out", str(tmp_path), "--duration", "5"])


def test_an_incomplete_flight_is_refused_without_force_unless_this_script_began_it(tmp_path, monkeypatch):
    (tmp_path / "logs" / "hover_gusts_s1").mkdir(parents=True)
    with pytest.raises(PropsenseError, match=r"hover_gusts_s1 exists but its flight is incomplete.*--force"):
        fs.main(["test", "--out", str(tmp_path)])
    assert not (tmp_path / "test.pairs").exists()
    made = {}

    def record(out, flight, duration, force):
        made[flight.name] = force
        return 1.0

    monkeypatch.setattr(fs, "make_flight", record)
    (tmp_path / "logs" / "hover_gusts_s1" / fs.MARK).write_text("")  # now it is the script's own
    assert fs.main(["test", "--out", str(tmp_path)]) == 0
    assert made == {"hover_gusts_s1": True, "lateral_sweep_s2": False, "aggressive_lateral_s3": False,
                    "climb_descent_s4": False, "yaw_turns_s5": False}


def test_a_pairs_file_that_lists_other_flights_is_kept_without_force(tmp_path, monkeypatch):
    monkeypatch.setattr(fs, "make_flight", lambda *args: 1.0)
    (tmp_path / "test.pairs").write_text("my own notes\n")
    with pytest.raises(PropsenseError, match=r"test.pairs exists and lists other flights.*--force"):
        fs.main(["test", "--out", str(tmp_path)])
    assert (tmp_path / "test.pairs").read_text() == "my own notes\n"
    assert fs.main(["test", "--out", str(tmp_path), "--force"]) == 0
    assert len((tmp_path / "test.pairs").read_text().splitlines()) == 5


def test_an_interrupt_stops_the_queue_with_one_line(tmp_path, monkeypatch, capsys):
    """Ctrl-C reaches the main thread while it waits for the flights: the one flight under way
    (held until the main thread is done) is the only one begun; the queued 49 are cancelled."""
    calls, release = [], threading.Event()

    def held(out, flight, duration, force):
        calls.append(flight.name)
        release.wait(10)
        return 1.0

    def interrupted(futures):
        raise KeyboardInterrupt
        yield

    monkeypatch.setattr(fs, "make_flight", held)
    monkeypatch.setattr(fs, "as_completed", interrupted)
    try:
        assert fs.main(["held-out", "--out", str(tmp_path), "--jobs", "1"]) == 130
    finally:
        release.set()
    assert "interrupted; run the same command again" in capsys.readouterr().err
    assert len(calls) <= 1 and not (tmp_path / "held-out.pairs").exists()


def test_the_duration_reaches_the_simulator_unrounded(tmp_path):
    simulate, frontend = fs.commands(tmp_path, fs.Flight("validation", 0), 20.1234567, force=False)
    assert simulate[simulate.index("--duration") + 1] == "20.1234567" and "--force" not in frontend


def test_one_short_flight_through_both_commands_and_a_failing_one(tmp_path, short_flight):
    out, flight = short_flight
    assert fs.is_complete(out, flight) and fs.made_otherwise(out, flight, 0.3) is None
    log, fe = fs.flight_dirs(out, flight)
    assert (log / "meta.toml").is_file() and len((fe / "measurements.csv").read_text().splitlines()) > 10
    with pytest.raises(PropsenseError, match=r"no_such_scenario_s0: `propsense simulate` failed: .*no_such_scenario"):
        fs.make_flight(tmp_path, fs.Flight("no_such_scenario", 0), 0.3, force=False)


@pytest.mark.parametrize("argv, says", [
    (["nope", "--out", "x"], "unknown flight set 'nope'; choose from tuning, tuning11, test, held-out"),
    (["test", "--out", "x", "--jobs", "0"], "--jobs must be at least 1"),
    (["test", "--out", "x", "--duration", "0"], "--duration must be positive")])
def test_bad_arguments_exit_2(argv, says, capsys):
    with pytest.raises(SystemExit) as exc:
        fs.main(argv)
    assert exc.value.code == 2
    assert f"flight_sets.py: error: {says}" in capsys.readouterr().err


def test_an_out_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(PropsenseError, match="is a file, not a directory"):
        fs.main(["test", "--out", str(tmp_path / "f")])
