"""The whole job on a short, low-resolution simulated flight: simulate -> frontend (both
detectors) -> all three back-ends -> evaluation report, as `propsense demo` runs it."""

import json

import numpy as np
import pytest

from propsense.cli import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    code = main([
        "demo", "--out", str(out), "--duration", "2", "--resolution", "640x360",
        "--scenarios", "validation,lateral_sweep", "--jobs", "1", "--quiet",
    ])
    assert code == 0
    return out


def test_demo_writes_every_report_file(demo_dir):
    import eval as evaluation

    for name in ("report.md", "summary.json", "video.mp4"):
        assert (demo_dir / name).is_file() and (demo_dir / name).stat().st_size > 0, name
    pngs = list((demo_dir / "figures").glob("*.png"))
    assert len(pngs) >= 6
    summary = json.loads((demo_dir / "summary.json").read_text())
    evaluation.validate_summary(summary)
    assert set(summary["sequences"]) == {"validation", "lateral_sweep"}
    for seq in ("validation", "lateral_sweep"):
        run = demo_dir / "runs" / seq
        for f in ("estimates_kf.csv", "estimates_fixed_lag.csv", "estimates_batch.csv", "estimates_kf.tum"):
            assert (run / f).is_file(), f
        for det in ("cc", "hdbscan"):
            for f in ("rpm.csv", "detections.csv", "measurements.csv", "timing.json"):
                assert (run / f"frontend_{det}" / f).is_file(), (det, f)


def test_demo_results_are_physically_sensible(demo_dir):
    """Loose bounds that any working pipeline meets on a 2 s flight and a broken one fails:
    RPM within 10 % (the paper's pipeline reaches 2.75 %), position within a metre."""
    summary = json.loads((demo_dir / "summary.json").read_text())
    seq = summary["sequences"]["lateral_sweep"]
    assert seq["rpm"]["cc"]["mape_pct"] < 10.0
    for backend in ("kf", "fixed_lag", "batch"):
        pos = np.asarray(seq["state"][backend]["pos_rmse_m"])
        assert np.all(np.isfinite(pos)) and np.all(pos < 1.0), (backend, pos)


def test_run_refuses_to_overwrite_estimates(demo_dir, capsys):
    log = demo_dir / "logs" / "lateral_sweep"
    out = demo_dir / "runs" / "lateral_sweep"
    code = main(["run", str(log), "--out", str(out), "--backend", "kf", "--quiet"])
    assert code == 2
    assert "--force" in capsys.readouterr().err
