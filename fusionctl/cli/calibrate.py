"""`fusionctl calibrate RUN_DIR... --out CALIBRATION.toml`: kinematic calibration from tracker data."""

from __future__ import annotations

import json

import click

from fusionctl.cli._common import run_dirs_argument
from fusionctl.core.calibration_parameters import MAX_BOUNDS_SCALE
from fusionctl.core.identification import MAX_CONDITION
from fusionctl.errors import ConfigError
from fusionctl.stages.calibrate import (VALIDATE_REGISTRATION, calibrate_runs, fitted_parameters,
                                        nominal_baseline_text)


def _um(v) -> str:
    return "-" if v is None else f"{v * 1e6:7.1f}"


def _rmse(entry: dict, key: str) -> float | None:
    s = entry.get(key)
    return None if not s else s["3d"]["rmse_m"]


@click.command("calibrate")
@run_dirs_argument
@click.option("--out", "out", type=click.Path(dir_okay=False), required=True, metavar="CALIBRATION.toml",
              help="Calibration file to write (DH deltas, compliance, registration).")
@click.option("--robot", metavar="MODEL", help="Nominal robot model to calibrate (default: run.toml's).")
@click.option("--no-compliance", is_flag=True, help="Identify the geometry only (no joint compliance).")
@click.option("--motion", is_flag=True, help="Also fit moving samples (weighted low; default: standstills only).")
@click.option("--gauge", type=click.Choice(("auto", "controller", "none")), default="auto", show_default=True,
              help="Take what one reflector cannot see (base about/along joint 1, the transform after joint 6) "
                   "from the controller's TCP, or keep it nominal.")
@click.option("--validate", "validate", multiple=True, type=click.Path(exists=True, file_okay=False),
              metavar="RUN", help="Held-out run to score the calibration on (repeatable; never fitted on).")
@click.option("--validate-registration", type=click.Choice(VALIDATE_REGISTRATION), default="reuse",
              show_default=True,
              help="Score held-out runs with the calibration's registration, or refit the registration on each "
                   "(kinematics fixed; for a tracker moved between recordings). Both scores are printed.")
@click.option("--bounds-scale", type=click.FloatRange(1.0, MAX_BOUNDS_SCALE), default=1.0, show_default=True,
              help="Widen the physical bounds on every parameter by this factor (10 mm / 20 mrad DH deltas, "
                   "50 mm SMR offset from the tool file's, compliance 0..1e-3 rad/N m).")
@click.option("--max-condition", type=click.FloatRange(min=1.0), default=MAX_CONDITION, show_default=True,
              help="Refuse a fit whose (unit-scaled) Jacobian is worse conditioned than this.")
@click.option("--compliance-joints", metavar="J,J,...", default=None,
              help="Pose tables: joints whose compliance under gravity is fitted (default 2,3,4,5).")
@click.option("--tilt-joints", metavar="J,J,...", default=None,
              help="Pose tables: joints whose bearing tilts under the gravity moment across its axis "
                   "(1: the base and its mount; default none).")
@click.option("--payload-kg", type=float, default=None, help="Pose tables: payload mass (default: the tool's).")
@click.option("--fit-payload", is_flag=True, help="Pose tables: fit the payload (reported undetermined when unstable).")
@click.option("--temperature", is_flag=True, help="Pose tables: temperature covariate (link growth, joint zero drift).")
@click.option("--orientation", is_flag=True,
              help="Pose tables: fit the full flange-to-probe transform from the probe orientations.")
@click.option("--loss", type=click.Choice(("linear", "soft_l1", "huber")), default=None,
              help="Pose tables: robust loss of the fit (default soft_l1).")
@click.option("--json", "as_json", is_flag=True, help="Print the fit as JSON: {file, runs, n_static, n_motion, the identified parameters "
                   "with their sigmas, gauge, notes, validation} (pose tables: the pose-table fit's summary).")
def command(run_dirs, out, robot, no_compliance, motion, gauge, validate, validate_registration, bounds_scale,
            max_condition, compliance_joints, tilt_joints, payload_kg, fit_payload, temperature, orientation, loss,
            as_json) -> None:
    """Identify joint offsets, identifiable DH deviations, joint compliance, the tracker
    registration and the SMR offset from laser-tracker data (standstills of the runs, or
    static pose tables), and write a calibration file that `fusionctl run --calibration` uses.

    Refused (exit 1, nothing written): fewer than 10 distinct standstill poses, a fit the
    data do not determine, a value outside the physical bounds, or a calibration worse
    than the nominal model on held-out points.

    \b
    Example:
      fusionctl calibrate runs/calibration_f100_r01 --out calibration.toml
      fusionctl calibrate runs/cal_* --out cal.toml --validate runs/triangle_f150_r01
    """
    from fusionctl.stages.poses import is_pose_run

    kinds = {is_pose_run(d) for d in (*run_dirs, *validate)}
    pose_only = {"--compliance-joints": compliance_joints is not None, "--tilt-joints": tilt_joints is not None,
                 "--payload-kg": payload_kg is not None,
                 "--fit-payload": fit_payload, "--temperature": temperature, "--orientation": orientation,
                 "--loss": loss is not None}
    if kinds == {True}:
        _pose_tables(run_dirs, out, robot, no_compliance, compliance_joints, payload_kg, fit_payload, temperature,
                     orientation, loss or "soft_l1", validate, as_json, tilt_joints)
        return
    if len(kinds) > 1:
        raise ConfigError("pose tables and recorded runs cannot be calibrated or validated together")
    used = [k for k, v in pose_only.items() if v]
    if used:
        raise ConfigError(f"{used[0]} applies to pose tables only", key=used[0])
    res = calibrate_runs(list(run_dirs), out, robot=robot, fit_compliance=not no_compliance, motion=motion,
                         gauge=gauge, validate=list(validate), validate_registration=validate_registration,
                         bounds_scale=bounds_scale, max_condition=max_condition)
    for note in res.notes:
        click.secho(f"note: {note}", fg="red" if note.startswith("WARNING") else "yellow", err=True)
    if as_json:
        click.echo(json.dumps(res.summary(), indent=2))
        return
    ident = res.identification
    click.echo(f"{out}: {res.data.n_static} standstill points ({ident.n_poses} distinct poses)"
               + (f" + {res.data.n_motion} moving samples" if res.data.n_motion else "")
               + f" from {', '.join(res.data.runs)}")
    click.echo(f"  residual RMS {_um(ident.rms_m).strip()} um, max {_um(ident.max_m).strip()} um "
               f"({nominal_baseline_text(ident)})")
    click.echo(f"  {len(ident.selection.kept)} parameters identified, {len(ident.selection.dropped)} held at zero "
               f"(not identifiable; listed in the file), condition {ident.selection.condition:.3g}:")
    for line in fitted_parameters(ident):
        click.echo(f"    {line}")
    if res.gauge is not None:
        click.echo(f"  gauge (joint 1 theta/d, joint 6) from the controller's TCP at {res.gauge.n_poses} poses: fit RMS "
                   f"{_um(res.gauge.rms_position_m).strip()} um")
    if res.holdout is not None:
        h = res.holdout
        click.echo(f"  hold-out check: {h['n_held_out']} points refitted without, RMS "
                   f"{_um(h['calibrated_rms_m']).strip()} um calibrated / {_um(h['nominal_rms_m']).strip()} um nominal")
    if res.validation:
        click.echo(f"  held out {'run':<24} {'SMR vs tracker':>15} {'(refit reg.)':>15} {'SMR vs truth':>13} "
                   f"{'TCP vs truth':>13}   3-D RMSE (um), calibrated / nominal")
        for v in res.validation:
            cal, nom = v.get("calibrated", {}), v.get("nominal", {})
            cells = [f"{_um(_rmse(cal, k)).strip()}/{_um(_rmse(nom, k)).strip()}"
                     for k in ("smr_vs_tracker", "smr_vs_tracker_refit", "smr_vs_truth", "tcp_vs_truth_base")]
            moved = "  TRACKER MOVED?" if v.get("tracker_moved") else ""
            click.echo(f"  {'':8} {v['run']:<24} {cells[0]:>15} {cells[1]:>15} {cells[2]:>13} {cells[3]:>13}{moved}")


def _joints(text: str | None, no_compliance: bool, *, default: tuple[int, ...] = (2, 3, 4, 5),
            key: str = "--compliance-joints") -> tuple[int, ...]:
    if no_compliance:
        return ()
    if text is None:
        return default
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"expected joint numbers like 2,3,4,5, got '{text}'", key=key) from None


def _mm(v: float) -> str:
    return f"{v * 1e3:.3f}"


def _pose_tables(run_dirs, out, robot, no_compliance, compliance_joints, payload_kg, fit_payload, temperature,
                 orientation, loss, validate, as_json, tilt_joints=None) -> None:
    from fusionctl.stages.poses import calibrate_pose_runs

    res = calibrate_pose_runs(list(run_dirs), out, robot=robot, compliance=_joints(compliance_joints, no_compliance),
                              payload_kg=payload_kg, fit_payload=fit_payload, temperature=temperature,
                              orientation=orientation, loss=loss, validate=list(validate),
                              tilt=_joints(tilt_joints, False, default=(), key="--tilt-joints"))
    for note in res.notes:
        click.secho(f"  note: {note}", fg="yellow", err=True)
    if as_json:
        click.echo(json.dumps(res.summary(), indent=2))
        return
    f = res.fit
    click.echo(f"{out}: {res.n_poses} poses from {', '.join(res.runs)} (pose tables, loss {f.opts.loss})")
    click.echo(f"  residual 3-D RMS {_mm(res.calibrated['3d']['rmse_m'])} mm, p95 {_mm(res.calibrated['3d']['p95_m'])} "
               f"mm, max {_mm(res.calibrated['3d']['max_m'])} mm (nominal model, own registration: RMS "
               f"{_mm(res.nominal['3d']['rmse_m'])} mm)")
    click.echo(f"  {len(f.selection.kept)} parameters identified by pivoted QR (condition {f.selection.condition:.3g}), "
               f"{len(f.selection.dropped)} held:")
    for name in f.selection.kept:
        click.echo(f"    {name:<18} {f.values[name]:+.6g} +- {f.std.get(name, float('nan')):.2g}")
    T = f.T_tracker_base()
    click.echo("  registration T_tracker_base: t = [" + ", ".join(f"{v:.5f}" for v in T[:3, 3]) + "] m")
    P = f.T_flange_probe()
    click.echo("  probe in the flange: [" + ", ".join(f"{v * 1e3:.3f}" for v in P[:3, 3]) + "] mm")
    if f.rotation_residual_rad is not None:
        from scipy.spatial.transform import Rotation

        r = f.rotation_residual_rad
        rpy = Rotation.from_matrix(P[:3, :3]).as_euler("XYZ", degrees=True)
        click.echo("  probe rotation in the flange (intrinsic XYZ): [" + ", ".join(f"{v:.3f}" for v in rpy) + "] deg"
                   + ("" if f.opts.orientation else " (after the position fit; --orientation fits it)"))
        click.echo(f"  orientation residual RMS {float((r ** 2).mean() ** 0.5) * 1e3:.3f} mrad, max {r.max() * 1e3:.3f} mrad")
    for ln, r in f.outliers[:20]:
        click.echo(f"  outlier: line {ln}, residual {r * 1e3:.3f} mm")
    if res.validation:
        click.echo(f"  held out {'table':<20} {'poses':>6} {'nominal':>9} {'fitted reg.':>12} {'refitted reg.':>14}"
                   "   3-D RMSE (mm)")
        for v in res.validation:
            click.echo(f"  {'':8} {v['run']:<20} {v['n_poses']:>6} {_mm(v['nominal_refitted']['3d']['rmse_m']):>9} "
                       f"{_mm(v['fitted_registration']['3d']['rmse_m']):>12} "
                       f"{_mm(v['refitted_registration']['3d']['rmse_m']):>14}")
