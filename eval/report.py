"""``report.md``, ``summary.json``, ``figures/*.png`` and the annotated video for a set of results."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from propsense.errors import PropsenseError

from . import figures as F
from .metrics import WARMUP_S, WINDOW_S
from .sequence import DETECTORS, SequenceResult
from .summary import aggregate_names, build_summary, validate_summary
from .tables import LABEL, build_tables


@dataclass
class ReportPaths:
    out_dir: Path
    report: Path
    summary: Path
    figures: dict[str, Path] = field(default_factory=dict)  # figure key -> PNG
    video: Path | None = None
    notes: list[str] = field(default_factory=list)


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


def write_report(results: list[SequenceResult], out_dir: str | Path, video: bool = True,
                 validation_name: str = "validation", video_seconds: float = 3.0) -> ReportPaths:
    """Write the whole evaluation report into ``out_dir`` (created if needed; files replaced).

    The validation sequence (``validation_name``, else the first result) is the one drawn
    alone (RPM vs truth, 3-D trajectories, video); the aggregate figures and tables are over
    the other sequences, or over the validation sequence when it is the only one.
    """
    if not results:
        raise PropsenseError("no sequence to report on")
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    summary = build_summary(results, validation_name)
    validate_summary(summary)  # the contract is checked on every write, not only in tests
    paths = ReportPaths(out, out / "report.md", out / "summary.json")
    paths.summary.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")

    val = next((r for r in results if r.name == validation_name), results[0])
    agg_names = aggregate_names([r.name for r in results], validation_name)
    agg = [r for r in results if r.name in agg_names]

    figs = paths.figures
    for det in DETECTORS:
        if det in val.rpm and val.rpm[det].n:
            figs[f"rpm_vs_truth_{det}"] = F.rpm_vs_truth(val, det, fig_dir / f"rpm_vs_truth_{det}.png")
        if any(det in r.rpm and r.rpm[det].n for r in agg):
            figs[f"rpm_error_hist_{det}"] = F.rpm_error_histograms(agg, det, fig_dir / f"rpm_error_hist_{det}.png")
            figs[f"rpm_windowed_error_{det}"] = F.rpm_windowed_error(agg, det, fig_dir / f"rpm_windowed_error_{det}.png")
    figs["state_error_bands"] = F.state_error_bands(agg, fig_dir / "state_error_bands.png")
    figs["trajectories_3d"] = F.trajectories_3d(val, fig_dir / "trajectories_3d.png")
    figs["recall_vs_distance"] = F.recall_vs_distance(agg, fig_dir / "recall_vs_distance.png")
    figs["timing"] = F.timing_bars(results, fig_dir / "timing.png")

    if video:
        from .video import render_video

        # The detector that found the most propellers makes the most telling video.
        candidates = [d for d in DETECTORS if (val.run_dir / f"frontend_{d}" / "detections.csv").is_file()]
        det = max(candidates, key=lambda d: (int(val.recall[d].detected.sum()) if d in val.recall else 0,
                                             -candidates.index(d)), default=None)
        if det is None:
            paths.notes.append(f"video skipped: no detections.csv under {val.run_dir}")
        else:
            try:
                paths.video = render_video(val, out / "video.mp4", detector=det, max_seconds=video_seconds)
            except PropsenseError as exc:  # the tables and figures are still worth writing
                paths.notes.append(f"video skipped: {exc}")

    paths.report.write_text(_markdown(results, summary, paths, val, agg_names, validation_name), encoding="utf-8")
    return paths


CAPTIONS = {
    "rpm_vs_truth": "RPM estimate (Kalman filter) and raw FFT peak vs the matched motor's ground truth, per "
                    "propeller, validation sequence.",
    "rpm_error_hist": "Per-propeller absolute RPM error distribution with density estimate; dashed: mean, "
                      "dotted: median.",
    "rpm_windowed_error": "Windowed mean absolute RPM error in 1 s bins, mean ± 1σ across sequences.",
    "state_error_bands": "Estimation error over time for position, velocity and roll/pitch, each back-end; "
                         "bottom right: position–velocity NEES against its 95% χ² band.",
    "trajectories_3d": "Target and observer 3-D trajectories (ground truth) with the estimated target, "
                       "validation sequence.",
    "recall_vs_distance": "Observer–target distance range per sequence and detection recall per distance bin.",
    "timing": "Processing time per front-end stage and back-end, as a real-time factor.",
}


def _caption(key: str) -> str:
    for prefix, text in CAPTIONS.items():
        if key.startswith(prefix):
            det = key[len(prefix) + 1:]
            return (f"{LABEL[det]} detector. " if det in LABEL else "") + text
    return key


def _estimator_params_text(params: dict | None) -> str:
    """The report's note of a sequence's estimator parameters: the fixed-lag window and the noise
    parameters set away from the defaults (``propsense run --noise-param``)."""
    if params is None:
        return "not recorded"
    lag = "" if params["lag_s"] is None else f"lag {params['lag_s']:g} s; "
    changed = params["changed_from_defaults"]
    return lag + ("default noise parameters" if not changed else
                  "noise: " + ", ".join(f"`{k}` = {'—' if v is None else f'{v:g}'}" for k, v in sorted(changed.items())))


def _markdown(results, summary, paths: ReportPaths, val: SequenceResult, agg_names, validation_name) -> str:
    out = paths.out_dir
    lines = [
        "# propsense evaluation report", "",
        f"Generated {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')} for {len(results)} sequence(s).", "",
        "| sequence | flight log | run directory | evaluated span [s] | estimators |", "|---|---|---|---:|---|",
    ]
    for r in results:
        lines.append(f"| {r.name} | `{r.log_dir}` | `{r.run_dir}` | {r.t_start_s + WARMUP_S:.2f} – {r.t_end_s:.2f} "
                     f"| {_estimator_params_text(r.estimator_params)} |")
    lines += [
        "",
        f"Aggregates (mean ± std, ddof 0) are over: {', '.join(agg_names)}"
        + (f" (the validation sequence '{validation_name}' is the tuning set and is left out)"
           if validation_name in [r.name for r in results] and validation_name not in agg_names else "") + ".",
        "",
        "**Conventions** (paper, Section IV): the first "
        f"{WARMUP_S * 1000:.0f} ms of each sequence are excluded; ground truth is interpolated to each estimate's "
        f"time stamp; the windowed error uses {WINDOW_S:g} s bins. Each tracked propeller is matched to the motor "
        "whose true hub is nearest in the image at that time (so IDs stay honest when the target yaws); "
        "per-propeller tables are by image-quadrant id as in the paper. Roll and pitch (truth and estimate) use the "
        "yaw-free decomposition φ = asin(−b_y), θ = atan2(b_x, b_z) of the body z-axis.",
        "",
    ]
    for t in build_tables(results, validation_name, summary=summary):
        lines += [t.to_markdown(), ""]
    lines += ["## Figures", ""]
    for key, p in paths.figures.items():
        lines += [f"![{key}]({_rel(p, out)})", "", f"*{_caption(key)}*", ""]
    if paths.video is not None:
        lines += ["## Video", "", f"[{_rel(paths.video, out)}]({_rel(paths.video, out)}): event frames of '{val.name}' "
                  "with the tracked propellers, their ids and live RPM (real-time playback; each frame shows one 10 ms chunk).", ""]
    notes = [f"{r.name}: {n}" for r in results for n in r.notes] + paths.notes
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    lines += ["Machine-readable results: [summary.json](summary.json) (contract in the README, section Evaluation).", ""]
    return "\n".join(lines)


__all__ = ["ReportPaths", "write_report"]
