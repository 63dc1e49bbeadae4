"""The report's figures as PNG, drawn headless (matplotlib's Agg canvas, no pyplot state).

Each function takes results and a path, draws one self-contained figure (title, axes with
units, legend) and returns the path. Time axes are seconds since the sequence start.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .sequence import BACKENDS, DETECTORS, SequenceResult
from .tables import LABEL, recall_curves
from .metrics import WARMUP_S, chi2_band

PROP_COLORS = {1: "tab:blue", 2: "tab:orange", 3: "tab:green", 4: "tab:red"}
BACKEND_COLORS = {"kf": "tab:blue", "fixed_lag": "tab:orange", "batch": "tab:green"}
DETECTOR_COLORS = {"cc": "tab:blue", "hdbscan": "tab:orange"}
DPI = 110


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


# --------------------------------------------------------------------------- RPM


def rpm_vs_truth(res: SequenceResult, detector: str, path: Path) -> Path:
    """RPM estimate (and raw FFT peak) against the matched motor's truth, one panel per prop_id."""
    r = res.rpm[detector]
    fig = _figure(11, 6.5)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    for ax, pid in zip(axes, (1, 2, 3, 4)):
        sel = r.prop_id == pid
        t = r.t_s[sel] - res.t_start_s
        if not sel.any():
            _empty(ax, f"prop {pid}: no evaluated rows")
        else:
            ax.plot(t, r.truth_rpm[sel], color="black", lw=1.6, label="ground truth (matched motor)")
            ax.plot(t, r.rpm_raw[sel], ".", ms=2.5, color="0.6", alpha=0.6, label="raw FFT peak")
            ax.plot(t, r.rpm[sel], color=PROP_COLORS[pid], lw=1.1, label="RPM Kalman filter")
            p = r.per_prop[pid]
            ax.set_title(f"prop {pid}: MAE {p.mae_rpm:.1f} RPM, corr {p.corr:.3f}", fontsize=10)
        ax.set_ylabel("speed [RPM]")
        ax.grid(alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("time since sequence start [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=3)
    fig.suptitle(f"{LABEL[detector]} detector: RPM estimate vs ground truth, sequence '{res.name}' "
                 f"(first {WARMUP_S * 1000:.0f} ms excluded)")
    return _save(fig, path)


def rpm_error_histograms(results: list[SequenceResult], detector: str, path: Path) -> Path:
    """Per-prop absolute-error histograms pooled over sequences, density overlay, mean/median lines."""
    from scipy.stats import gaussian_kde

    fig = _figure(11, 6.5)
    axes = fig.subplots(2, 2).ravel()
    for ax, pid in zip(axes, (1, 2, 3, 4)):
        err = np.concatenate([np.abs(r.rpm[detector].error[r.rpm[detector].prop_id == pid])
                              for r in results if detector in r.rpm] or [np.zeros(0)])
        err = err[np.isfinite(err)]
        if err.size == 0:
            _empty(ax, f"prop {pid}: no samples")
        else:
            ax.hist(err, bins=min(40, max(5, err.size // 10)), density=True, color=PROP_COLORS[pid], alpha=0.55,
                    label=f"|error|, n = {err.size}")
            if err.size > 2 and np.ptp(err) > 0:
                x = np.linspace(0, err.max(), 200)
                ax.plot(x, gaussian_kde(err)(x), color="black", lw=1, label="density estimate")
            mean, med = float(err.mean()), float(np.median(err))
            ax.axvline(mean, color="crimson", ls="--", lw=1.5, label=f"mean {mean:.1f} RPM")
            ax.axvline(med, color="navy", ls=":", lw=1.8, label=f"median {med:.1f} RPM")
            ax.legend(fontsize=8)
        ax.set_title(f"prop {pid}", fontsize=10)
        ax.set_xlabel("absolute RPM error [RPM]")
        ax.set_ylabel("density [1/RPM]")
        ax.grid(alpha=0.3)
    n = sum(detector in r.rpm for r in results)
    fig.suptitle(f"{LABEL[detector]} detector: per-propeller absolute RPM error, {n} sequence(s) pooled")
    return _save(fig, path)


def _stack_bins(series: list[np.ndarray]) -> np.ndarray:
    n = max((len(s) for s in series), default=0)
    out = np.full((len(series), n), np.nan)
    for i, s in enumerate(series):
        out[i, : len(s)] = s
    return out


def _mean_std_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(invalid="ignore"), np.testing.suppress_warnings() as sup:
        sup.filter(RuntimeWarning)
        return np.nanmean(a, axis=0), np.nanstd(a, axis=0)


def rpm_windowed_error(results: list[SequenceResult], detector: str, path: Path) -> Path:
    """Windowed MAE ē_p(k) in 1 s bins per prop, mean ± 1σ across sequences."""
    fig = _figure(10, 5)
    ax = fig.subplots()
    n_seq = sum(detector in r.rpm for r in results)
    drawn = False
    for pid in (1, 2, 3, 4):
        wins = [r.rpm[detector].windowed[pid] for r in results
                if detector in r.rpm and pid in r.rpm[detector].windowed]
        if not wins:
            continue
        a = _stack_bins([w.value for w in wins])
        width = wins[0].edges_s[1] - wins[0].edges_s[0]
        centres = (np.arange(a.shape[1]) + 0.5) * width
        mean, std = _mean_std_rows(a)
        ax.plot(centres, mean, "o-", color=PROP_COLORS[pid], label=f"prop {pid} mean")
        if n_seq > 1:
            ax.fill_between(centres, mean - std, mean + std, color=PROP_COLORS[pid], alpha=0.2,
                            label=f"prop {pid} ±1σ across sequences")
        drawn = True
    if not drawn:
        _empty(ax, "no RPM rows evaluated")
    ax.set_xlabel("time since sequence start [s] (1 s bins W_k = [k, k+1))")
    ax.set_ylabel("windowed mean absolute error [RPM]")
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(fontsize=8, ncol=2)
    note = " (one sequence: no spread band)" if n_seq == 1 else ", mean ± 1σ across sequences"
    ax.set_title(f"{LABEL[detector]} detector: windowed RPM error over {n_seq} sequence(s){note}")
    return _save(fig, path)


# --------------------------------------------------------------------------- state


STATE_PANEL = [("px", "position x error [m]"), ("py", "position y error [m]"), ("pz", "position z error [m]"),
               ("vx", "velocity x error [m/s]"), ("vy", "velocity y error [m/s]"), ("vz", "velocity z error [m/s]"),
               ("roll_deg", "roll error [°]"), ("pitch_deg", "pitch error [°]")]


def _binned(t: np.ndarray, y: np.ndarray, bin_s: float, n_bins: int) -> np.ndarray:
    k = np.floor(t / bin_s).astype(int)
    ok = (k >= 0) & (k < n_bins) & np.isfinite(y)
    cnt = np.bincount(k[ok], minlength=n_bins)
    tot = np.bincount(k[ok], weights=y[ok], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)


def state_error_bands(results: list[SequenceResult], path: Path, bin_s: float = 0.1) -> Path:
    """Estimation error over time per component, mean ± 1σ, every back-end (paper's error-band figure).

    With several sequences, errors are averaged in ``bin_s`` bins per sequence and the band
    is ±1σ across sequences; with one sequence the band is the back-end's own reported ±1σ.
    """
    fig = _figure(14, 9.5)
    axes = fig.subplots(3, 3, sharex=True).ravel()
    duration = max((r.t_end_s - r.t_start_s for r in results), default=1.0)
    n_bins = max(int(np.ceil(duration / bin_s)), 1)
    centres = (np.arange(n_bins) + 0.5) * bin_s
    single = len(results) == 1
    any_backend = False
    for b in BACKENDS:
        runs = [r for r in results if b in r.state and r.state[b].n > 0]
        if not runs:
            continue
        any_backend = True
        c = BACKEND_COLORS[b]
        for j, (_, ylabel) in enumerate(STATE_PANEL):
            ax = axes[j]
            if single:
                s = runs[0].state[b]
                t = s.t_s - runs[0].t_start_s
                ax.plot(t, s.error[:, j], color=c, lw=1, label=f"{LABEL[b]} error")
                ax.fill_between(t, -s.sigma[:, j], s.sigma[:, j], color=c, alpha=0.15, label=f"{LABEL[b]} ±1σ reported")
            else:
                a = np.stack([_binned(r.state[b].t_s - r.t_start_s, r.state[b].error[:, j], bin_s, n_bins) for r in runs])
                mean, std = _mean_std_rows(a)
                ax.plot(centres, mean, color=c, lw=1.2, label=f"{LABEL[b]} mean")
                ax.fill_between(centres, mean - std, mean + std, color=c, alpha=0.2,
                                label=f"{LABEL[b]} ±1σ across sequences")
            ax.set_ylabel(ylabel)
        ax = axes[8]
        for r in runs[:1] if single else runs:
            s = r.state[b]
            ax.semilogy(s.t_s - r.t_start_s, s.nees, color=c, lw=0.8, alpha=0.8 if single else 0.4,
                        label=f"{LABEL[b]}" if r is runs[0] else None)
    lo, hi = chi2_band(6)
    axes[8].axhspan(lo, hi, color="0.85", zorder=0, label="95% χ²(6) band")
    axes[8].set_ylabel("position–velocity NEES (6 dof)")
    for ax in axes:
        ax.grid(alpha=0.3)
    for ax in axes[:8]:
        ax.axhline(0, color="0.3", lw=0.6)
    for ax in axes[6:]:
        ax.set_xlabel("time since sequence start [s]")
    if not any_backend:
        _empty(axes[0], "no estimates to evaluate")
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=6)
    axes[8].legend(fontsize=8)
    what = "sequence '" + results[0].name + "', band = reported ±1σ" if single else \
        f"mean ± 1σ across {len(results)} sequences in {bin_s:g} s bins"
    fig.suptitle(f"State estimation error over time by back-end ({what})")
    return _save(fig, path)


def trajectories_3d(res: SequenceResult, path: Path) -> Path:
    """Target and observer 3-D trajectories (ground truth) with each back-end's target estimate."""
    fig = _figure(9, 7.5)
    ax = fig.add_subplot(projection="3d")
    tp, op = res.truth_target_p, res.truth_observer_p
    ax.plot(tp[:, 0], tp[:, 1], tp[:, 2], color="black", lw=2, label="target (ground truth)")
    ax.plot(op[:, 0], op[:, 1], op[:, 2], color="tab:purple", lw=2, label="observer (ground truth)")
    ax.scatter(*tp[0], color="black", marker="o", s=30, label="start")
    ax.scatter(*op[0], color="tab:purple", marker="o", s=30)
    for b in BACKENDS:
        if b in res.state and res.state[b].n:
            e = res.state[b].estimate
            ax.plot(e[:, 0], e[:, 1], e[:, 2], color=BACKEND_COLORS[b], lw=1, alpha=0.8, label=f"target, {LABEL[b]} estimate")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"Target and observer trajectories in the world frame, sequence '{res.name}'")
    return _save(fig, path)


def recall_vs_distance(results: list[SequenceResult], path: Path) -> Path:
    """(a) observer–target distance range per sequence, (b) detection recall per distance bin."""
    fig = _figure(12, 5)
    ax_range, ax_rec = fig.subplots(1, 2, width_ratios=[1, 1.6])
    data, names = [], []
    for r in results:
        d = next((r.recall[det].distance_m for det in DETECTORS if det in r.recall), None)
        if d is not None and d.size:
            data.append(d)
            names.append(r.name)
    if data:
        import matplotlib

        # 'orientation' replaced 'vert' in matplotlib 3.10 (and 'vert' warns from 3.11).
        horizontal = ({"orientation": "horizontal"} if tuple(int(x) for x in matplotlib.__version__.split(".")[:2]) >= (3, 10)
                      else {"vert": False})
        ax_range.boxplot(data, whis=(0, 100), **horizontal)
        ax_range.set_yticks(range(1, len(names) + 1), names)
    else:
        _empty(ax_range, "no distance samples")
    ax_range.set_xlabel("observer–target distance [m]")
    ax_range.set_title("(a) distance range per sequence (whiskers: min–max)", fontsize=10)
    ax_range.grid(alpha=0.3)
    edges, curves = recall_curves(results)
    width = np.diff(edges)
    n_det = max(len(curves), 1)
    for i, (det, c) in enumerate(curves.items()):
        x = edges[:-1] + width * (i + 0.5) / n_det
        ok = c.visible > 0
        ax_rec.bar(x[ok], c.recall[ok], width=width[ok] / n_det * 0.9, color=DETECTOR_COLORS[det], alpha=0.8,
                   label=f"{LABEL[det]} (overall {c.detected.sum() / max(c.visible.sum(), 1):.3f})")
        # a tick at each bar's top keeps a zero recall visible (a bar of height 0 is not)
        ax_rec.plot(x[ok], c.recall[ok], ls="none", marker="_", ms=14, mew=2.5, color=DETECTOR_COLORS[det])
    if not curves:
        _empty(ax_rec, "no detections.csv to evaluate")
    ax_rec.set_ylim(-0.03, 1.05)  # room for the zero-recall ticks
    ax_rec.set_xlabel("observer–target distance [m]")
    ax_rec.set_ylabel("detection recall (detected / visible motor-chunks)")
    ax_rec.set_title("(b) detection recall vs distance", fontsize=10)
    ax_rec.grid(alpha=0.3)
    if curves:
        ax_rec.legend(fontsize=9, loc="lower left")
    fig.suptitle("Propeller detection vs observer–target distance")
    return _save(fig, path)


def timing_bars(results: list[SequenceResult], path: Path) -> Path:
    """Processing time per front-end stage and back-end, as a real-time factor."""
    fig = _figure(10, 4.8)
    ax = fig.subplots()
    duration = sum(r.timing.duration_s or 0.0 for r in results)
    labels, values, colors = [], [], []
    for det in DETECTORS:
        totals: dict[str, float] = {}
        for r in results:
            for k, v in r.timing.stages_s.get(det, {}).items():
                totals[k] = totals.get(k, 0.0) + v
        for k, v in totals.items():
            labels.append(f"{LABEL[det]}: {k}")
            values.append(v)
            colors.append(DETECTOR_COLORS[det])
    for b in BACKENDS:
        s = sum(r.timing.backend_s.get(b, 0.0) for r in results)
        if any(b in r.timing.backend_s for r in results):
            labels.append(f"back-end: {LABEL[b]}")
            values.append(s)
            colors.append("tab:green")
    if values and duration > 0:
        rtf = np.asarray(values) / duration
        y = np.arange(len(values))
        ax.barh(y, rtf, color=colors)
        ax.set_yticks(y, labels)
        ax.invert_yaxis()
        ax.axvline(1.0, color="crimson", ls="--", label="real time (factor 1)")
        for yi, v, s in zip(y, rtf, values):
            ax.text(v, yi, f" {s:.2f} s", va="center", fontsize=8)
        ax.legend()
    else:
        _empty(ax, "no timing.json with a duration")
    ax.set_xlabel(f"real-time factor = processing time / {duration:.1f} s of data")
    ax.set_title("Processing time per stage (sum over sequences)")
    ax.grid(alpha=0.3, axis="x")
    return _save(fig, path)


__all__ = ["rpm_vs_truth", "rpm_error_histograms", "rpm_windowed_error", "state_error_bands", "trajectories_3d",
           "recall_vs_distance", "timing_bars"]
