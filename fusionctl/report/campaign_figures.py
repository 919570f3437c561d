"""The campaign and sweep reports' figures: every path and feed at a glance, one bar chart
per path and feed (mean over repetitions, their spread and each repetition), and each
estimator's error against a swept parameter. Errors in µm; see ``run_figures`` for the
``Figure`` contract.
"""

from __future__ import annotations

import numpy as np

from fusionctl.report.drawing import (
    METRIC_TITLE, Figure, bar_panel, encode_png, new_figure, report_style, safe_label,
)
from fusionctl.report.model import colour


@report_style
def group_bars(group, ref: str = "tracker") -> Figure:
    """RMSE and maxAE per axis for one path and feed, mean over repetitions with their spread."""
    meta = Figure(f"bars_{group.file_key}", f"{group.title}: RMSE and maxAE over {len(group.runs)} repetition(s)")
    names = [n for n in group.estimators if group.stats.get(ref, {}).get(n)]
    if not names:
        meta.reason = f"No metrics against the {ref} in this group."
        return meta
    axes_names = ["x", "y", "z"]          # z is not in the paper's figures: its tick says so
    fig, axes = new_figure(9.5, 3.4, 1, 2, margins=(0.75, 1.5, 0.3, 0.6), wspace=0.28)
    for ax, metric in zip(axes[0], ("rmse_m", "maxae_m")):
        vals, spread, pts = [], [], []
        for n in names:
            v, s, p = {}, {}, {}
            for a in axes_names:
                st = group.stat(ref, n, a, metric)
                v[a] = st.mean * 1e6 if st else None
                s[a] = st.std * 1e6 if st and st.std is not None else None
                p[a] = [x * 1e6 for x in st.values] if st else []
            vals.append(v), spread.append(s), pts.append(p)
        handles = bar_panel(ax, names, names, axes_names, vals, spread, pts)
        ax.set_xticks(np.arange(len(axes_names)), ["x", "y", "z\n(not in the paper)"])
        ax.set_title(METRIC_TITLE[metric])
        ax.set_ylabel(f"{METRIC_TITLE[metric]} (µm)")
    axes[0, 1].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    meta.png = encode_png(fig)
    meta.caption = ("Bars: mean over repetitions; whiskers: ±1 standard deviation over repetitions; "
                    f"dots: each repetition. Against the {ref}. z is not in the paper's figures.")
    return meta


@report_style
def campaign_overview(agg, ref: str = "tracker") -> Figure:
    """Std per axis and improvement over RPD for every path and feed."""
    meta = Figure("overview", "Every path and feed: error Std per axis and improvement over RPD")
    groups = [g for g in agg.groups if g.stats.get(ref)]
    names = agg.estimators
    if not groups or not names:
        meta.reason = f"No run has metrics against the {ref}."
        return meta
    others = [n for n in names if n != "rpd"]
    ncols = 3 if others and any("rpd" in g.estimators for g in groups) else 2
    fig, axes = new_figure(3.5 * ncols + 1.5, 3.9, 1, ncols, margins=(0.75, 1.5, 0.3, 0.75), wspace=0.35)
    width = 0.8 / max(len(names), 1)
    xs = np.arange(len(groups))
    for ax, axis in zip(axes[0][:2], ("x", "y")):
        top = 0.0
        for k, n in enumerate(names):
            st = [g.stat(ref, n, axis, "std_m") for g in groups]
            m = np.array([s.mean * 1e6 if s else np.nan for s in st])
            e = np.array([s.std * 1e6 if s and s.std is not None else np.nan for s in st])  # none for n = 1
            ax.bar(xs + (k - (len(names) - 1) / 2) * width, m, width * 0.92,
                   yerr=e if np.isfinite(e).any() else None, capsize=2,
                   color=colour(n), label=safe_label(n), error_kw={"lw": 0.8})
            top = max(top, np.nanmax(m + np.nan_to_num(e)) if np.isfinite(m).any() else 0)
        ax.set_xticks(xs, [g.title.replace(" at ", "\n") for g in groups], fontsize=7.5)
        ax.set_ylabel(f"Std of the {axis} error (µm)")
        ax.set_title(f"Std, {axis} axis (the paper's Tables 4–6)")
        ax.set_ylim(0, top * 1.12 if top > 0 else 1)
        ax.grid(axis="x", visible=False)
    if ncols == 3:
        ax = axes[0][2]
        w2 = 0.8 / max(len(others), 1)
        floor = -100.0  # below -100 % (an estimator more than twice RPD's error) the bar is cut
        lowest = 0.0
        for k, n in enumerate(others):
            imp = np.array([g.improvement(ref, n, "3d", "rmse_m") if g.improvement(ref, n, "3d", "rmse_m")
                            is not None else np.nan for g in groups])
            shown = np.maximum(imp, floor)
            x = xs + (k - (len(others) - 1) / 2) * w2
            bars = ax.bar(x, shown, w2 * 0.92, color=colour(n), label=safe_label(n))
            for b, v, sv in zip(bars, imp, shown):
                if not np.isfinite(v):
                    continue
                lowest = min(lowest, sv)
                if v < floor:
                    b.set_hatch("///")
                    b.set_edgecolor("white")
                ax.annotate(f"{v:+.0f}", (b.get_x() + b.get_width() / 2, sv), textcoords="offset points",
                            xytext=(0, 2 if sv >= 0 else -8), ha="center", fontsize=6.5,
                            fontweight="bold" if v < floor else "normal")
        ax.axhline(0, color="#333333", lw=0.8)
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, lowest * 1.12), max(hi, 5.0))
        ax.set_xticks(xs, [g.title.replace(" at ", "\n") for g in groups], fontsize=7.5)
        ax.set_ylabel("3-D RMSE lower than RPD by (%)")
        ax.set_title("Improvement over RPD (+ = better)")
        ax.grid(axis="x", visible=False)
    axes[0, -1].legend(*axes[0, 0].get_legend_handles_labels(), loc="upper left", bbox_to_anchor=(1.02, 1.0))
    meta.png = encode_png(fig)
    meta.caption = ("Std: mean over repetitions, whiskers ±1 standard deviation over repetitions. "
                    "Improvement: 100 × (RPD − estimator) / RPD of the repetition means of the 3-D RMSE.")
    return meta


def campaign_figures(agg) -> list[Figure]:
    """The campaign report's figures: the overview, then one bar chart per path and feed."""
    return [campaign_overview(agg)] + [group_bars(g) for g in agg.groups]


@report_style
def sweep_figure(series, index: int) -> Figure:
    """Each estimator's error and each fused estimator's marginal gain against one swept
    parameter: dots are repetitions, the line their mean, whiskers ±1 std."""
    title = f"{series.key}: {series.metric.removesuffix('_m').upper()} (3-D) against the {series.reference}"
    meta = Figure(f"sweep_{index:02d}", title)
    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    # a vector value (per-axis noise) is placed at the mean of its components
    vector = all(isinstance(v, list) and v and all(number(c) for c in v) for v in series.x)
    numeric = vector or all(number(v) for v in series.x)
    if not series.x or not any(any(p) for p in series.errors.values()):
        meta.reason = "No scored run at any value of this parameter."
        return meta
    if vector:
        xs = np.array([np.mean(v) for v in series.x], float)
    else:
        xs = np.asarray(series.x, float) if numeric else np.arange(len(series.x), dtype=float)
    fig, axes = new_figure(10.5, 3.6, 1, 2, margins=(0.75, 1.6, 0.3, 0.55), wspace=0.3)
    for ax, data, ylabel in ((axes[0, 0], series.errors, "error (µm)"),
                             (axes[0, 1], series.gains, "marginal gain of the fusion (µm)")):
        for name, per_point in data.items():
            if not any(per_point):
                continue
            st = {"color": colour(name)}
            mean = np.array([np.mean(p) * 1e6 if p else np.nan for p in per_point])
            sd = np.array([np.std(p, ddof=1) * 1e6 if len(p) > 1 else 0.0 for p in per_point])
            ax.errorbar(xs, mean, yerr=sd, color=st.get("color"), label=safe_label(name), capsize=3, lw=1.2)
            for x, p in zip(xs, per_point):
                ax.plot([x] * len(p), np.asarray(p) * 1e6, "o", ms=2.5, color=st.get("color"), alpha=0.6)
        if data is series.gains:
            ax.axhline(0.0, color="0.5", lw=0.8, ls="--")
        ax.set_xlabel(series.key + (" (mean of the components)" if vector else ""))
        ax.set_ylabel(ylabel)
        if data is series.errors:
            lo = min((min(p) for per in data.values() for p in per if p), default=0.0)
            hi = max((max(p) for per in data.values() for p in per if p), default=0.0)
            if lo > 0 and hi / lo > 10:   # RPD beside calibrated estimators: a log axis shows both
                ax.set_yscale("log")
        if not numeric:
            ax.set_xticks(xs, [str(v) for v in series.x])
        elif np.all(xs > 0) and xs.max() / xs.min() >= 10:
            ax.set_xscale("log")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    axes[0, 1].legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    meta.png = encode_png(fig)
    meta.caption = ("Left: each estimator's error; right: each fused estimator's error below the best non-fused "
                    "estimator with the same calibration (positive = the fusion pays off). Dots: repetitions; "
                    "line: their mean; whiskers: ±1 standard deviation over the repetitions.")
    return meta
