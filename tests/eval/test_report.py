"""write_report end to end on fabricated sequences: every file, readable, consistent."""

import io
import json
import re

import cv2
import numpy as np
import pytest

from eval import evaluate_sequence, print_tables, validate_summary, write_report
from propsense.events import EVENT_DTYPE, SensorSize

EXPECTED_FIGURES = {
    "rpm_vs_truth_cc", "rpm_vs_truth_hdbscan", "rpm_error_hist_cc", "rpm_error_hist_hdbscan",
    "rpm_windowed_error_cc", "rpm_windowed_error_hdbscan", "state_error_bands", "trajectories_3d",
    "recall_vs_distance", "timing",
}


def write_events(log_dir, fabric, duration_s=1.0, per_chunk=200):
    """A small EVT3 file: events scattered over each hub's propeller disk, chunk by chunk."""
    from propsense.io import open_writer

    rng = np.random.default_rng(5)
    meta = fabric.make_meta()
    with open_writer(log_dir / "events.raw", "evt3", SensorSize(fabric.CAMERA.width, fabric.CAMERA.height)) as w:
        for k in range(int(duration_s / fabric.CHUNK_S)):
            tc = (k + 0.5) * fabric.CHUNK_S
            p, v, R = fabric.truth_trajectory(np.array([tc]))
            hubs = fabric.hub_pixels(p, R, meta)[0]
            ev = np.zeros(per_chunk, EVENT_DTYPE)
            j = rng.integers(0, 4, per_chunk)
            xy = hubs[j] + rng.uniform(-5, 5, (per_chunk, 2))
            ev["x"] = np.clip(xy[:, 0], 0, fabric.CAMERA.width - 1)
            ev["y"] = np.clip(xy[:, 1], 0, fabric.CAMERA.height - 1)
            ev["p"] = rng.integers(0, 2, per_chunk)
            ev["t"] = np.sort(rng.integers(int(k * fabric.CHUNK_S * 1e6), int((k + 1) * fabric.CHUNK_S * 1e6), per_chunk))
            w.write(ev)


@pytest.fixture(scope="module")
def report_inputs(tmp_path_factory, fabric):
    tmp_path = tmp_path_factory.mktemp("report_inputs")
    results = []
    for name in ("validation", "test1"):
        log = fabric.write_log(tmp_path / "logs" / name)
        if name == "validation":
            write_events(log, fabric)
        fab = fabric.write_run(tmp_path / "run" / name, log)
        results.append(evaluate_sequence(fab.log_dir, fab.run_dir))
    return results


def test_report_writes_every_file(tmp_path, report_inputs):
    out = tmp_path / "report"
    paths = write_report(report_inputs, out, video=True, video_seconds=0.5)
    assert set(paths.figures) == EXPECTED_FIGURES
    for key, p in paths.figures.items():
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 300 and img.shape[1] > 600, key
        assert img.std() > 10, f"{key} looks blank"
    md = paths.report.read_text()
    for p in paths.figures.values():
        assert f"(figures/{p.name})" in md
    for title in ("Table I", "Table II", "Table III", "Consistency: where the NEES leaves its band",
                  "Smoothers against the KF", "recall", "Processing time", "stage"):
        assert title in md
    # the paper's figures quoted beside ours
    for quoted in ("136.2 ± 63.0", "0.655", "0.30 ± 0.35", "9.18 ± 2.29"):
        assert quoted in md
    # every markdown table row has as many cells as its header
    for block in re.findall(r"((?:^\|.*\|\n)+)", md, flags=re.M):
        rows = block.strip().splitlines()
        assert len({r.count("|") for r in rows}) == 1, rows[0]
    summary = json.loads(paths.summary.read_text())
    validate_summary(summary)
    assert set(summary["sequences"]) == {"validation", "test1"}
    assert summary["aggregate"]["sequences"] == ["test1"]

    assert paths.video == out / "video.mp4"
    cap = cv2.VideoCapture(str(paths.video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    # 0.5 s after the 0.3 s warm-up, played in real time at 30 fps: 15 frames of one 10 ms chunk each
    assert n == 15 and ok
    assert frame.shape[1] >= 640  # upscaled from 320 px so the labels stay legible
    assert "video.mp4" in md


def test_print_tables_to_console(report_inputs):
    from rich.console import Console

    buf = io.StringIO()
    print_tables(report_inputs, Console(file=buf, width=200))
    text = buf.getvalue()
    assert "Table I" in text and "136.2 ± 63.0" in text and "x [m]" in text


def test_a_table_too_wide_for_the_terminal_is_printed_with_its_rows_as_columns(report_inputs):
    from rich.console import Console

    def printed(width: int) -> list[str]:
        buf = io.StringIO()
        print_tables(report_inputs, Console(file=buf, width=width))
        text = buf.getvalue()
        start = text.index("Consistency")
        return text[start:text.index("Smoothers against the KF", start)].splitlines()

    # 200 columns hold the consistency table's twelve: one row per back-end, its shares and axes across
    wide = printed(200)
    assert any("below [%]" in line and "pitch" in line for line in wide)
    assert any(line.startswith("│ KF ") for line in wide)
    # 80 do not: a row per share and per axis, a column per back-end, no value cut short
    narrow = printed(80)
    assert any(line.startswith("│ below [%]") for line in narrow)
    assert any(line.startswith("│ pitch ") for line in narrow)
    assert not any("…" in line for line in narrow if line.startswith("│"))


def test_missing_and_empty_outputs_are_reported_not_fatal(tmp_path, fabric):
    """One sequence ran only CC and the KF; another's frontend tracked nothing (header-only
    tables) and its KF produced no row. Metrics are null, figures for what is missing are
    left out, the notes say why, and every file is still written."""
    from propsense.io.tables import write_table
    from propsense.records import DETECTION_DTYPE, ESTIMATE_DTYPE, RPM_DTYPE

    log = fabric.write_log(tmp_path / "logs" / "validation")
    partial = fabric.write_run(tmp_path / "run" / "validation", log, detectors=("cc",), backends=("kf",))
    empty_log = fabric.write_log(tmp_path / "logs" / "empty")
    write_events(empty_log, fabric, duration_s=0.5)
    run = tmp_path / "run" / "empty"
    for det in ("cc", "hdbscan"):
        (run / f"frontend_{det}").mkdir(parents=True)
        write_table(run / f"frontend_{det}" / "rpm.csv", np.zeros(0, RPM_DTYPE))
        write_table(run / f"frontend_{det}" / "detections.csv", np.zeros(0, DETECTION_DTYPE))
    write_table(run / "estimates_kf.csv", np.zeros(0, ESTIMATE_DTYPE))
    empty = evaluate_sequence(empty_log, run)
    assert empty.rpm["cc"].n == 0 and np.isnan(empty.rpm["cc"].mae_rpm)
    assert empty.state["kf"].n == 0
    assert empty.recall["cc"].recall == 0.0  # hubs were visible, nothing detected

    results = [evaluate_sequence(partial.log_dir, partial.run_dir), empty]
    paths = write_report(results, tmp_path / "out", video=False)
    assert paths.video is None and not (tmp_path / "out" / "video.mp4").exists()
    summary = json.loads(paths.summary.read_text())
    validate_summary(summary)
    assert summary["sequences"]["empty"]["rpm"]["cc"]["mae_rpm"] is None
    assert set(summary["sequences"]["validation"]["state"]) == {"kf"}
    assert summary["aggregate"]["sequences"] == ["empty"]
    # the validation sequence ran CC only: no HDBSCAN RPM figure; the empty one scored no row
    assert "rpm_vs_truth_cc" in paths.figures and "rpm_vs_truth_hdbscan" not in paths.figures
    assert "rpm_error_hist_cc" not in paths.figures
    assert paths.figures["state_error_bands"].is_file()
    md = paths.report.read_text()
    assert "estimates_batch.csv" in md and "no valid row" in md
    # a video of a sequence where nothing was detected still shows the events
    from eval.video import render_video

    video = render_video(empty, tmp_path / "empty.mp4", detector="cc", max_seconds=0.05, frame_every_s=0.01)
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5  # every 10 ms chunk
    cap.release()
