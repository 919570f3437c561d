"""Figures of a pose-table evaluation: residual over the workspace, against temperature, histogram.

Input: evaluation/pose_residuals.parquet (``fusionctl.stages.poses.evaluate_pose_run``):
per pose the nominal and (when evaluated with a calibration) calibrated residuals (m), the
flange position in base (m) and the temperature (degC) when the table has one.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from fusionctl.report.drawing import Figure, encode_png, new_figure, report_style


def _norms(res: pl.DataFrame, model: str) -> np.ndarray | None:
    cols = [f"{model}_{a}" for a in "xyz"]
    if not all(c in res.columns for c in cols):
        return None
    return np.linalg.norm(res.select(cols).to_numpy(), axis=1) * 1e3


def _models(res: pl.DataFrame) -> list[tuple[str, np.ndarray]]:
    return [(m, n) for m in ("nominal", "calibrated") if (n := _norms(res, m)) is not None]


@report_style
def workspace(res: pl.DataFrame) -> Figure:
    fig = Figure("pose-workspace", "Residual over the workspace",
                 "3-D residual (mm) of each pose at its flange position in base, seen from above and from the side.")
    models = _models(res)
    base = res.select("base_x", "base_y", "base_z").to_numpy()
    f, axes = new_figure(10, 3.6 * len(models), len(models), 2, margins=(0.7, 0.9, 0.35, 0.5))
    vmax = max(float(np.percentile(n, 99)) for _, n in models)
    for row, (name, n) in enumerate(models):
        order = np.argsort(n)
        for col, (i, j, lab) in enumerate(((0, 1, "y"), (0, 2, "z"))):
            ax = axes[row][col]
            sc = ax.scatter(base[order, i], base[order, j], c=n[order], s=4, cmap="viridis", vmin=0, vmax=vmax,
                            linewidths=0)
            ax.set_xlabel("base x (m)")
            ax.set_ylabel(f"base {lab} (m)")
            ax.set_title(f"{name}: RMS {np.sqrt(np.mean(n ** 2)):.3f} mm")
            ax.set_aspect("equal", adjustable="datalim")
        f.colorbar(sc, ax=axes[row][1], label="3-D residual (mm)")
    fig.png = encode_png(f)
    return fig


@report_style
def temperature(res: pl.DataFrame) -> Figure:
    fig = Figure("pose-temperature", "Residual against temperature",
                 "3-D residual (mm) of each pose against the temperature of its measurement.")
    if "temperature" not in res.columns:
        fig.reason = "the table has no temperature"
        return fig
    t = res["temperature"].to_numpy()
    f, axes = new_figure(10, 3.2)
    ax = axes[0][0]
    for name, n in _models(res):
        ax.scatter(t, n, s=3, alpha=0.5, label=name, linewidths=0)
    ax.set_xlabel("temperature (degC)")
    ax.set_ylabel("3-D residual (mm)")
    ax.legend()
    fig.png = encode_png(f)
    return fig


@report_style
def histogram(res: pl.DataFrame) -> Figure:
    fig = Figure("pose-histogram", "Residual histogram", "Distribution of the 3-D residuals (mm).")
    f, axes = new_figure(10, 3.2)
    ax = axes[0][0]
    models = _models(res)
    top = max(float(n.max()) for _, n in models)
    bins = np.linspace(0, top, 60)
    for name, n in models:
        ax.hist(n, bins=bins, alpha=0.55, label=f"{name} (p95 {np.percentile(n, 95):.3f} mm)")
    ax.set_xlabel("3-D residual (mm)")
    ax.set_ylabel("poses")
    ax.legend()
    fig.png = encode_png(f)
    return fig


def pose_figures(res: pl.DataFrame) -> list[Figure]:
    return [workspace(res), temperature(res), histogram(res)]
