"""EKF accuracy on the simulated paper campaign, against truth: RPD vs the EKFs per path and axis.

Simulates the ``[simulate]`` campaign of pipelines/walderich2024.toml (quick: repetition 1
of each path only) into a temporary folder, ingests it, calibrates on its calibration run
(``fusionctl calibrate``: DH deltas + joint compliance), and scores against the true TCP
(truth.parquet) the per-axis RMSE, averaged over the repetitions as the paper does, of

    rpd                    the controller's TCP (the baseline)
    fk / ekf  (nominal)    the paper's setup: nominal DH table -> FK error masks the fusion
    fk / ekf-elastic (fitted)  calibration fitted on the calibration run (fk with its static
                           deflection correction; ekf-elastic with RTS smoothing)
    fk / ekf-elastic (true)    the simulator's true DH deltas, compliance and mounted tool
    ekf-elastic (true, filter)  the same without smoothing (causal)

The fitted rows carry the calibration's own error (and its gauge: what a tracker cannot
observe is taken from the controller), the same for fk and ekf-elastic.

and whether each is at most half of RPD's RMSE on every axis of every path. Runs for
minutes (25 runs); ``--quick`` takes 5.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

AXES = ("x", "y", "z")


def _true_context(run: Path):
    from fusionctl.io.parquet import read_table
    from fusionctl.plugin import RobotContext
    from fusionctl.robots import load_robot, load_tool
    from fusionctl.rundir import RunDir
    from fusionctl.sim.truth import true_robot

    cal, tool = true_robot(read_table(RunDir(run).truth)[1]["truth"], load_tool("sensing-unit"))
    return RobotContext.build(load_robot("ur5e"), tool, cal)


def _truth(run: Path) -> tuple[np.ndarray, np.ndarray]:
    from fusionctl.io.parquet import read_table
    from fusionctl.rundir import RunDir

    df, _ = read_table(RunDir(run).truth)
    return df["t_ns"].to_numpy(), df.select(["tcp_x", "tcp_y", "tcp_z"]).to_numpy()


def _rmse(est, tt: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    ref = np.column_stack([np.interp(est.t_ns, tt, tcp[:, j]) for j in range(3)])
    return np.sqrt(((est.xyz - ref) ** 2).mean(axis=0))


def run(quick: bool = False) -> dict:
    """Simulate, ingest, calibrate and score; returns per-path RMSE tables (um) and the verdicts."""
    from fusionctl.config import build_config, load_toml
    from fusionctl.campaign.pipeline import pipelines_dir
    from fusionctl.estimators import RunContext, call_estimator, registry
    from fusionctl.sim import parse_simulate, simulate_campaign
    from fusionctl.stages.calibrate import calibrate_runs
    from fusionctl.stages.ingest import ingest_run
    from fusionctl.stages.estimate import load_aligned, robot_context

    pipeline = Path(pipelines_dir()) / "walderich2024.toml"
    spec = parse_simulate(load_toml(pipeline), file=pipeline)
    reg = registry()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fusionctl-bench-ekf-acc-") as tmp:
        runs = simulate_campaign(spec, Path(tmp) / "camp", only="*_r01" if quick else None, jobs=2)
        for r in runs:
            ingest_run(r)
        cal_runs = [r for r in runs if r.name.startswith("calibration")]
        fitted = Path(tmp) / "fitted.toml"
        calibrate_runs(cal_runs, fitted)
        jobs = {  # label: (estimator, context kind, config values)
            "rpd": ("rpd", "nominal", {}),
            "fk (nominal)": ("fk", "nominal", {}),
            "ekf (nominal, paper)": ("ekf", "nominal", {}),
            "fk (fitted, deflection)": ("fk", "fitted", {}),
            "ekf-elastic (fitted, rts)": ("ekf-elastic", "fitted", {"smoother": "rts"}),
            "fk (true, deflection)": ("fk", "true", {}),
            "ekf-elastic (true, rts)": ("ekf-elastic", "true", {"smoother": "rts"}),
            "ekf-elastic (true, filter)": ("ekf-elastic", "true", {}),
        }
        table: dict[str, dict[str, list[np.ndarray]]] = {}
        for r in runs:
            if r in cal_runs:
                continue
            path = r.name.rsplit("_r", 1)[0]
            aligned = load_aligned(r)
            ctx = {"nominal": robot_context(aligned.info, calibration="none"),
                   "fitted": robot_context(aligned.info, calibration=fitted), "true": _true_context(r)}
            tt, tcp = _truth(r)
            for label, (name, kind, values) in jobs.items():
                cls = reg.load(name)
                est = call_estimator(cls, RunContext(aligned=aligned, robot=ctx[kind], plugin=name,
                                                     config=build_config(cls.Config, values)))
                est.validate(name)
                table.setdefault(path, {}).setdefault(label, []).append(_rmse(est, tt, tcp))
    out: dict = {"runs": len(runs), "seconds": round(time.perf_counter() - started, 1)}
    verdict: dict[str, bool] = {}
    for path, rows in sorted(table.items()):
        rpd = np.mean(rows["rpd"], axis=0)
        lines = {}
        for label, values in rows.items():
            m = np.mean(values, axis=0)
            lines[label] = " ".join(f"{a}={v * 1e6:7.1f}" for a, v in zip(AXES, m)) + \
                ("" if label == "rpd" else "   ratio " + " ".join(f"{v:.2f}" for v in m / rpd))
            if label != "rpd":
                verdict[label] = verdict.get(label, True) and bool(np.all(m <= 0.5 * rpd))
        out[f"rmse_um[{path}] (mean of {len(rows['rpd'])})"] = lines
    out["at_most_half_of_rpd_on_every_path_and_axis"] = verdict
    return out
