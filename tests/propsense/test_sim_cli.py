"""`propsense simulate` and `propsense.sim.simulate`: the flight log written, determinism, refusals."""

import numpy as np
import pytest

from propsense.cli import main
from propsense.config import load_meta
from propsense.flightlog import FlightLog
from propsense.sim import SCENARIOS, simulate

REQUIRED = ["validation", "hover_gusts", "lateral_sweep", "aggressive_lateral", "climb_descent", "yaw_turns"]
FILES = ["events.raw", "meta.toml", "observer.csv", "gt_target.csv", "gt_rpm.csv", "gt_hubs_px.csv"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    out = []
    for name in ("a", "b"):
        out.append(simulate(root / name, scenario="validation", duration_s=0.3, seed=11, resolution=(320, 180),
                            progress=False))
    return out


def test_flight_log_written_and_readable(two_runs):
    s = two_runs[0]
    for f in FILES:
        assert (s.path / f).is_file(), f
    log = FlightLog(s.path)
    assert log.meta.events.format == "evt3"
    assert (log.meta.camera.width, log.meta.camera.height) == (320, 180)
    assert log.meta.extra["simulation"]["scenario"] == "validation"
    assert log.meta.extra["simulation"]["seed"] == 11
    assert log.meta.vehicle.motor_ids() == [1, 2, 3, 4]
    assert log.meta.vehicle.k_roll < 0 and log.meta.vehicle.k_pitch < 0
    n = 0
    last = -1
    for chunk in log.iter_chunks():
        ev = chunk.events
        n += len(ev)
        if len(ev):
            assert ev["t"][0] >= last
            last = ev["t"][-1]
            assert ev["x"].max() < 320 and ev["y"].max() < 180
    assert n == s.events > 10_000
    rpm = log.rpm_truth()
    assert rpm.rpm.shape[1] == 4 and 4000 < rpm.rpm.mean() < 6000
    truth = log.target_truth()
    obs = log.observer()
    assert truth.t_s[-1] == pytest.approx(0.3) and obs.t_s[-1] == pytest.approx(0.3)
    # the target is 3.5-6 m below the observer, roughly under it
    d = obs.p - truth.p
    assert np.all((d[:, 2] > 3.0) & (d[:, 2] < 6.5))
    hubs = log.hubs_truth()
    assert np.isfinite(hubs.uv).all()  # all four hubs in view in this scenario
    assert (hubs.uv[..., 0] < 320).all() and (hubs.uv[..., 1] < 180).all()


def test_same_seed_same_bytes(two_runs):
    a, b = two_runs
    for f in FILES:
        assert (a.path / f).read_bytes() == (b.path / f).read_bytes(), f


def test_cli_list_names_every_scenario(capsys):
    assert main(["simulate", "--list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = [line.split()[0] for line in lines]
    assert names == list(SCENARIOS)
    assert set(REQUIRED) <= set(names)


@pytest.mark.parametrize("argv, message", [
    (["--duration", "0"], "positive"),
    (["--duration", "-2"], "positive"),
    (["--duration", "nan"], "positive"),
    (["--duration", "1e-5"], "at least 0.001 s"),
    (["--scenario", "loop_the_loop"], "unknown scenario"),
    (["--resolution", "12"], "WxH"),
    (["--resolution", "8x8"], "resolution"),
])
def test_cli_refuses_bad_arguments(tmp_path, capsys, argv, message):
    out = tmp_path / "log"
    assert main(["simulate", str(out), "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err
    assert not out.exists()


def test_cli_refuses_existing_log_without_force(two_runs, capsys):
    path = two_runs[0].path
    before = (path / "events.raw").read_bytes()
    assert main(["simulate", str(path), "--duration", "0.1", "--resolution", "320x180", "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (path / "events.raw").read_bytes() == before
    assert load_meta(path).extra["simulation"]["duration_s"] == 0.3
