"""The report's tables, built once from the results and rendered as markdown or rich.

Numbers come from :func:`eval.summary.build_summary` (so the tables and ``summary.json``
never disagree), except recall per distance bin and per-stage timing which need the series.
The paper's figures (:mod:`eval.paper`) sit in their own rows beside ours.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import paper
from .metrics import distance_bin_edges, recall_by_distance
from .sequence import BACKENDS, DETECTORS, SequenceResult
from .summary import STATE_AXES, aggregate_names, build_summary

LABEL = {"cc": "CC", "hdbscan": "HDBSCAN", "kf": "KF", "fixed_lag": "fixed-lag", "batch": "batch"}
DASH = "—"


@dataclass
class Table:
    title: str
    headers: list[str]
    rows: list[list[str]]
    caption: str = ""
    section_breaks: list[int] = field(default_factory=list)  # row indices starting a new group
    #: how many leading columns name a row (0: none); a table with them is printed transposed
    #: where it is too wide for the terminal and that makes it narrower (:func:`print_tables`)
    label_columns: int = 0

    def to_markdown(self) -> str:
        out = [f"**{self.title}**", ""]
        out.append("| " + " | ".join(self.headers) + " |")
        out.append("|" + "|".join("---" if i == 0 else "---:" for i in range(len(self.headers))) + "|")
        for r in self.rows:
            out.append("| " + " | ".join(r) + " |")
        if self.caption:
            out += ["", self.caption]
        return "\n".join(out) + "\n"

    def transposed(self) -> "Table":
        """Rows become columns (headed by their first ``label_columns`` cells): for the
        terminal, where a table with many metric columns and few rows would not fit."""
        k = self.label_columns
        heads = [" ".join(c for c in r[:k] if c) for r in self.rows]
        rows = [[self.headers[j]] + [r[j] for r in self.rows] for j in range(k, len(self.headers))]
        return Table(self.title, [" / ".join(self.headers[:k])] + heads, rows, self.caption)

    def to_rich(self):
        from rich.markup import escape
        from rich.table import Table as RichTable

        # Units in brackets ("[m]") would otherwise be read as rich markup and vanish.
        t = RichTable(title=escape(self.title), caption=escape(self.caption) if self.caption else None,
                      caption_justify="left")
        for i, h in enumerate(self.headers):
            t.add_column(escape(h), justify="left" if i == 0 else "right")
        for i, r in enumerate(self.rows):
            t.add_row(*(escape(c) for c in r), end_section=(i + 1) in self.section_breaks)
        return t


def fmt(x, nd: int = 2) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return DASH
    return f"{x:.{nd}f}"


def fmt_pm(ms: dict | None, nd: int = 2, index: int | None = None, single: bool = False, spread: str = "std") -> str:
    """'mean ± std' of an aggregate entry (``spread`` "sem": ± its standard error); just the
    mean when there is one sequence or no spread."""
    if not ms:
        return DASH
    m, s = ms.get("mean"), ms.get(spread)
    if index is not None:
        m = m[index] if m is not None else None
        s = s[index] if s is not None else None
    if m is None:
        return DASH
    return fmt(m, nd) if single or s is None else f"{fmt(m, nd)} ± {fmt(s, nd)}"


def _pm(pair, nd: int = 2) -> str:
    return f"{pair[0]:.{nd}f} ± {pair[1]:.{nd}f}"


def table_rpm(summary: dict) -> Table:
    agg = summary["aggregate"]
    names = agg.get("sequences", list(summary["sequences"]))
    single = len(names) == 1
    rows, breaks = [], []
    for det in DETECTORS:
        a = agg["rpm"].get(det)
        p = paper.TABLE_I[det]
        if a is not None:
            rows.append([f"{LABEL[det]} (ours)", fmt_pm(a["mae_rpm"], 1, single=single),
                         fmt_pm(a["rmse_rpm"], 1, single=single), fmt_pm(a["mape_pct"], 2, single=single),
                         fmt_pm(a["corr"], 3, single=single), fmt_pm(a.get("mae_raw_rpm"), 1, single=single),
                         fmt_pm(a.get("recall"), 3, single=single)])
        rows.append([f"{LABEL[det]} (paper)", _pm(p["mae_rpm"], 1), _pm(p["rmse_rpm"], 1), f"{p['mape_pct']:.2f}",
                     f"{p['corr']:.3f}", DASH, DASH])
        breaks.append(len(rows))
    return Table(
        "Table I: propeller frequency estimation (RPM Kalman filter output)",
        ["Method", "MAE [RPM]", "RMSE [RPM]", "MAPE [%]", "Corr.", "raw-FFT MAE [RPM]", "recall"],
        rows,
        caption=(f"Ours: mean ± std (ddof 0) over {len(names)} sequence(s) ({', '.join(names)}); "
                 "paper: five real test flights."),
        section_breaks=breaks[:-1],
    )


def table_per_prop(summary: dict) -> Table:
    agg = summary["aggregate"]
    single = len(agg.get("sequences", [])) == 1
    pids = [1, 2, 3, 4]
    rows, breaks = [], []
    for key, nd, what in (("mae_rpm", 1, "MAE"), ("corr", 3, "Corr.")):
        for det in DETECTORS:
            a = agg["rpm"].get(det)
            if a is not None:
                rows.append([f"{LABEL[det]} {what} (ours)"]
                            + [fmt_pm(a.get(f"prop_{p}_{key}"), nd, single=single) for p in pids])
            rows.append([f"{LABEL[det]} {what} (paper)"] + [f"{paper.TABLE_II[det][key][p]:.{nd}f}" for p in pids])
        breaks.append(len(rows))
    return Table("Table II: per-propeller MAE [RPM] and correlation", ["", "Prop 1", "Prop 2", "Prop 3", "Prop 4"],
                 rows, caption="Propellers by image-quadrant id (1 top-right, anticlockwise), as the paper.",
                 section_breaks=breaks[:-1])


STATE_HEADERS = ["x [m]", "y [m]", "z [m]", "vx [m/s]", "vy [m/s]", "vz [m/s]", "roll [°]", "pitch [°]"]


def _state_cells(e: dict) -> list[str]:
    return ([fmt(x, 3) for x in e["pos_rmse_m"]] + [fmt(x, 3) for x in e["vel_rmse_mps"]]
            + [fmt(e["roll_rmse_deg"], 2), fmt(e["pitch_rmse_deg"], 2), fmt(e["nees_in_band_pct"], 1)])


def table_state(summary: dict) -> Table:
    rows, breaks = [], []
    for name, seq in summary["sequences"].items():
        for b in BACKENDS:
            if b in seq["state"]:
                rows.append([name, LABEL[b]] + _state_cells(seq["state"][b]))
        breaks.append(len(rows))
    agg = summary["aggregate"]
    names = agg.get("sequences", [])
    single = len(names) == 1
    for b in BACKENDS:
        a = agg["state"].get(b)
        if a is None or single:  # one sequence: its own rows above are the aggregate
            continue
        cells = ([fmt_pm(a["pos_rmse_m"], 2, index=j, single=single) for j in range(3)]
                 + [fmt_pm(a["vel_rmse_mps"], 2, index=j, single=single) for j in range(3)]
                 + [fmt_pm(a[k], 2, single=single) for k in ("roll_rmse_deg", "pitch_rmse_deg")]
                 + [fmt_pm(a["nees_in_band_pct"], 1, single=single)])
        rows.append(["Mean ± std", LABEL[b]] + cells)
    P = paper.TABLE_III
    rows.append(["paper (mean ± std)", "KF"] + [_pm(x) for x in P["pos_rmse_m"]] + [_pm(x) for x in P["vel_rmse_mps"]]
                + [_pm(P["roll_rmse_deg"]), _pm(P["pitch_rmse_deg"]), DASH])
    return Table(
        "Table III: state estimation RMSE per sequence and back-end",
        ["Sequence", "Back-end"] + STATE_HEADERS + ["NEES in 95% band [%]"],
        rows,
        caption=(f"Mean ± std (ddof 0) over {len(names)} sequence(s): {', '.join(names)}. NEES: 6-D position–velocity "
                 "with its full covariance; a consistent estimator has about 95% of samples in the band."),
        section_breaks=breaks, label_columns=2,
    )


def table_against_kf(summary: dict) -> Table | None:
    """The smoothers against the KF on the aggregate's sequences (``state_against_kf``), per
    axis: the geometric mean of RMSE / KF RMSE, the worst sequence's ratio, and on how many
    sequences the back-end is below the KF and ≥ 30 % below (the issue's targets for the
    fixed-lag and the batch); with each back-end's NEES in band, mean ± standard error."""
    agg = summary["aggregate"]
    vs = agg.get("state_against_kf") or {}
    if not vs:
        return None
    rows, breaks = [], []
    for b, e in vs.items():
        n = e["n"]
        rows.append([LABEL[b], "RMSE / KF's, geometric mean"] + [fmt(x, 2) for x in e["rmse_ratio_geo_mean"]])
        rows.append(["", "worst sequence"] + [fmt(x, 2) for x in e["rmse_ratio_worst"]])
        rows.append(["", "sequences below the KF"] + [f"{k} / {m}" for k, m in zip(e["n_below"], n)])
        rows.append(["", "sequences ≥ 30 % below"] + [f"{k} / {m}" for k, m in zip(e["n_below_30pct"], n)])
        breaks.append(len(rows))
    nees = []
    for b in BACKENDS:
        ms = agg["state"].get(b, {}).get("nees_in_band_pct")
        if ms and ms.get("mean") is not None:
            nees.append(f"{LABEL[b]} {fmt_pm(ms, 1, spread='sem')}")
    names = agg.get("sequences", [])
    return Table(
        "Smoothers against the KF (RMSE ratio per axis over the same sequences)",
        ["Back-end", "", "x", "y", "z", "vx", "vy", "vz", "roll", "pitch"], rows,
        caption=(f"Over {len(names)} sequence(s). A ratio below 1 is below the KF's RMSE; 0.70 is 30 % below. "
                 "NEES in 95 % band, mean ± standard error of the mean: " + (", ".join(nees) or DASH) + " %."),
        section_breaks=breaks, label_columns=2,
    )


def table_consistency(summary: dict) -> Table | None:
    """Where each back-end's consistency fails (the aggregate's mean over its sequences): the
    shares of the 6-D NEES in, below and above its 95 % band, and error / σ RMS per axis."""
    agg = summary["aggregate"]
    rows = []
    for b in BACKENDS:
        a = agg["state"].get(b)
        if not a or "normalised_error_rms" not in a:
            continue
        shares = [fmt((a.get(k) or {}).get("mean"), 1)
                  for k in ("nees_in_band_pct", "nees_below_band_pct", "nees_above_band_pct")]
        ratios = a["normalised_error_rms"].get("mean") or [None] * len(STATE_AXES)
        rows.append([LABEL[b]] + shares + [fmt(x, 2) for x in ratios])
    if not rows:
        return None
    names = agg.get("sequences", [])
    return Table(
        "Consistency: where the NEES leaves its band, and error / σ per axis",
        ["Back-end", "in band [%]", "below [%]", "above [%]", "x", "y", "z", "vx", "vy", "vz", "roll", "pitch"], rows,
        caption=(f"Mean over {len(names)} sequence(s). A consistent estimator has 95 % of its 6-D position–velocity "
                 "NEES in the band, 2.5 % on each side, and an error / σ RMS of 1 on every axis: below the band "
                 "and below 1 its σ are too wide, above too narrow."),
        label_columns=1,
    )


def _pair(a, b, nd: int) -> str:
    return f"{fmt(a, nd)} / {fmt(b, nd)}"


def _measurement_cells(e: dict, mean: bool = False) -> list[str]:
    g = (lambda k: e[k]["mean"]) if mean else (lambda k: e[k])
    cells = [_pair(g("bz_err_median_deg"), g("bz_err_p95_deg"), 1), _pair(g("yaw_err_median_deg"), g("yaw_err_p95_deg"), 1)]
    for m in ("span", "pnp"):
        med = g(f"{m}_err_median_m")
        cells += [" / ".join(fmt(x, 3) for x in med), fmt(g(f"{m}_err_p95_m")[2], 3), fmt(g(f"{m}_valid_pct"), 0)]
    return cells


def table_measurements(summary: dict) -> Table | None:
    rows, breaks = [], []
    for name, seq in summary["sequences"].items():
        for d in DETECTORS:
            if d in seq.get("measurements", {}):
                rows.append([name, LABEL[d]] + _measurement_cells(seq["measurements"][d]))
        breaks.append(len(rows))
    if not rows:
        return None
    agg = summary["aggregate"]
    names = agg.get("sequences", [])
    if len(names) > 1:
        for d in DETECTORS:
            if d in agg.get("measurements", {}):
                rows.append(["Mean", LABEL[d]] + _measurement_cells(agg["measurements"][d], mean=True))
    return Table(
        "Geometry measurements per chunk vs truth: b_z, yaw, and position by span (paper) and PnP",
        ["Sequence", "Detector", "b_z error med / p95 [°]", "yaw error med / p95 [°]",
         "span error x / y / z median [m]", "span error z p95 [m]", "span valid [%]",
         "PnP error x / y / z median [m]", "PnP error z p95 [m]", "PnP valid [%]"],
        rows,
        caption=(f"Mean of the per-sequence figures over {len(names)} sequence(s): {', '.join(names)}. Absolute errors of the "
                 "measurements the estimators are given (before any filtering), stamped at the chunk centre; both "
                 "position methods on the same chunks (span: Z = f D / d as the paper; PnP: planar PnP on the four hubs). "
                 "Yaw: PnP with the layout's symmetry resolved by the rotors' spin senses. The paper gives no "
                 "per-measurement figures (its Table III is of the filtered state)."),
        section_breaks=breaks, label_columns=2,
    )


def recall_curves(results: list[SequenceResult], width_m: float | None = None):
    """Pooled recall per distance bin for each detector, with common edges."""
    pooled = {d: [r.recall[d] for r in results if d in r.recall] for d in DETECTORS}
    all_d = np.concatenate([s.distance_m for v in pooled.values() for s in v] or [np.zeros(0)])
    if width_m is None and all_d.size:
        span = float(all_d.max() - all_d.min())
        width_m = 0.5 if span > 4 else (0.25 if span > 1 else None)
    edges = distance_bin_edges(all_d, width_m=width_m, n_bins=6)
    curves = {}
    for d, samples in pooled.items():
        if samples:
            dist = np.concatenate([s.distance_m for s in samples])
            hit = np.concatenate([s.detected for s in samples])
            curves[d] = recall_by_distance(dist, hit, edges)
    return edges, curves


def table_recall(results: list[SequenceResult]) -> Table | None:
    edges, curves = recall_curves(results)
    if not curves:
        return None
    rows = []
    first = next(iter(curves.values()))
    for k in range(len(edges) - 1):
        if first.visible[k] == 0 and all(c.visible[k] == 0 for c in curves.values()):
            continue
        row = [f"{edges[k]:.2f} – {edges[k + 1]:.2f}"]
        for d in DETECTORS:
            if d in curves:
                c = curves[d]
                row.append(fmt(float(c.recall[k]), 3) + f" ({int(c.detected[k])}/{int(c.visible[k])})")
        rows.append(row)
    return Table("Detection recall vs observer–target distance",
                 ["distance [m]"] + [f"{LABEL[d]} recall (detected/visible)" for d in DETECTORS if d in curves], rows,
                 caption=("A motor counts in a chunk when its true hub is in the image; it is detected when a valid "
                          "detection lies within one apparent propeller radius of the hub. All sequences pooled."))


def table_timing(results: list[SequenceResult]) -> Table:
    rows, breaks = [], []
    for r in results:
        tm = r.timing
        parts = [(f"frontend {LABEL[d]}", tm.frontend_s[d]) for d in DETECTORS if d in tm.frontend_s]
        parts += [(LABEL[b], tm.backend_s[b]) for b in BACKENDS if b in tm.backend_s]
        for i, (what, sec) in enumerate(parts or [(DASH, None)]):
            head = [r.name, DASH if tm.events is None else f"{tm.events:,}", fmt(tm.duration_s, 2)] if i == 0 else ["", "", ""]
            rows.append(head + [what, fmt(sec, 3), fmt(tm.real_time_factor(sec), 3)])
        breaks.append(len(rows))
    return Table("Processing time per sequence",
                 ["Sequence", "events", "duration [s]", "component", "time [s]", "real-time factor"], rows,
                 caption="Real-time factor = processing time / sequence duration (below 1 is faster than real time).",
                 section_breaks=breaks[:-1])


def table_stages(results: list[SequenceResult]) -> Table | None:
    rows = []
    for d in DETECTORS:
        totals: dict[str, float] = {}
        duration = 0.0
        for r in results:
            st = r.timing.stages_s.get(d)
            if not st:
                continue
            duration += r.timing.duration_s or 0.0
            for k, v in st.items():
                totals[k] = totals.get(k, 0.0) + v
        if not totals:
            continue
        total = sum(totals.values())
        for k, v in totals.items():
            rows.append([LABEL[d], k, f"{v:.3f}", fmt(100 * v / total if total else None, 1),
                         fmt(v / duration if duration else None, 3)])
        rows.append([LABEL[d], "all stages", f"{total:.3f}", "100.0", fmt(total / duration if duration else None, 3)])
    if not rows:
        return None
    return Table("Front-end time per stage (summed over sequences)",
                 ["Detector", "stage", "time [s]", "share [%]", "real-time factor"], rows)


def build_tables(results: list[SequenceResult], validation_name: str | None = "validation",
                 summary: dict | None = None) -> list[Table]:
    summary = summary or build_summary(results, validation_name)
    tables = [table_rpm(summary), table_per_prop(summary), table_state(summary)]
    for extra in (table_consistency(summary), table_against_kf(summary)):
        if extra is not None:
            tables.append(extra)
    meas = table_measurements(summary)
    if meas is not None:
        tables.append(meas)
    agg = set(aggregate_names([r.name for r in results], validation_name))
    rec = table_recall([r for r in results if r.name in agg])
    tables += [t for t in (rec, table_timing(results), table_stages(results)) if t is not None]
    return tables


def print_tables(results: list[SequenceResult], console=None, validation_name: str | None = "validation") -> None:
    """Print every table to a rich console (a new one on stdout when none is given)."""
    if console is None:
        from rich.console import Console

        console = Console()
    unbounded = console.options.update_width(10_000)  # a table's natural width, not the console's

    def width(renderable) -> int:
        return console.measure(renderable, options=unbounded).maximum

    for t in build_tables(results, validation_name):
        shown = t.to_rich()
        if t.label_columns and width(shown) > console.width:
            # many metric columns and few rows: as columns the rows may fit where the metrics do not
            turned = t.transposed().to_rich()
            if width(turned) < width(shown):
                shown = turned
        console.print(shown)
        console.print()


__all__ = ["Table", "build_tables", "print_tables", "recall_curves", "table_against_kf", "table_consistency"]
