"""The parameters of a kinematic calibration (``fusionctl.core.identification``): their
names in priority order, the kind and unit of each, the physical bounds a fitted or loaded
calibration must keep, and a ``Calibration``'s values by name.

Names: registration ``t_x..t_z`` (m) and ``omega_x..omega_z`` (rad), the SMR offset
``smr_x..smr_z`` (m, in ``tool``), DH deltas ``delta_<kind>[j]`` (rad or m, joints 1..6),
joint compliance ``compliance[j]`` (rad/N m) and the clock's ``time_shift`` (s).
"""

from __future__ import annotations

import numpy as np

from fusionctl.core.robot import N_JOINTS, Calibration

DH_KINDS = ("theta", "a", "alpha", "d")   # priority order after the registration
REGISTRATION_NAMES = ("t_x", "t_y", "t_z", "omega_x", "omega_y", "omega_z")
SMR_NAMES = ("smr_x", "smr_y", "smr_z")
TIME_SHIFT = "time_shift"


def parameter_names(with_compliance: bool = True, with_time_shift: bool = False) -> tuple[str, ...]:
    """All parameters in priority order; joints are numbered 1..6 as in the DH table."""
    names = list(REGISTRATION_NAMES) + list(SMR_NAMES)
    for kind in DH_KINDS:
        names += [f"delta_{kind}[{j + 1}]" for j in range(N_JOINTS)]
    if with_compliance:
        names += [f"compliance[{j + 1}]" for j in range(N_JOINTS)]
    if with_time_shift:
        names.append(TIME_SHIFT)
    return tuple(names)


MAX_COMPLIANCE = 1e-3   # rad/N m: a joint softer than 1000 N m/rad would not hold a payload
MAX_BOUNDS_SCALE = 10.0  # the widest the physical bounds may be widened (what a calibration file may hold)

# Physical bounds (the default plausibility of a UR-class arm and a laser tracker setup), as
# |value| limits of each kind of parameter; the SMR offset's is about the tool file's prior.
BOUNDS = {"delta_theta": 0.02, "delta_alpha": 0.02,        # rad (1.1 degree)
          "delta_a": 0.01, "delta_d": 0.01,                # m
          "smr": 0.05,                                     # m from the tool file's SMR
          "t": 100.0,                                      # m: tracker-to-base distance (AT930 range)
          "compliance": MAX_COMPLIANCE,                    # rad/N m, and never negative
          TIME_SHIFT: 0.02}                                # s: what clock alignment may leave
_UNITS = {"delta_theta": (1e6, "urad"), "delta_alpha": (1e6, "urad"), "delta_a": (1e6, "um"),
          "delta_d": (1e6, "um"), "smr": (1e3, "mm"), "t": (1.0, "m"), "compliance": (1.0, "rad/N m"),
          TIME_SHIFT: (1e3, "ms"), "omega": (1e6, "urad")}


def parameter_kind(name: str) -> str:
    """delta_theta | delta_a | delta_d | delta_alpha | smr | t | omega | compliance | time_shift."""
    return name.split("[", 1)[0] if "[" in name else name.split("_", 1)[0] if name != TIME_SHIFT else name


def format_parameter(name: str, value: float, std: float | None = None) -> str:
    """``name value +- std unit`` in the unit a reader checks it in (um, urad, mm, ms)."""
    scale, unit = _UNITS.get(parameter_kind(name), (1.0, ""))
    if parameter_kind(name) == "compliance":
        return f"{name} {value:.4g}" + (f" +- {std:.2g}" if std is not None else "") + f" {unit}"
    d = 3 if parameter_kind(name) in ("smr", TIME_SHIFT) else 2
    return f"{name} {value * scale:+.{d}f}" + (f" +- {std * scale:.{d}f}" if std is not None else "") + f" {unit}"


def bound_violations(values: dict[str, float], *, smr_prior: np.ndarray, scale: float = 1.0) -> list[str]:
    """Parameters outside the physical bounds (``BOUNDS`` times ``scale``; compliance also
    below 0): one line each. ``values`` maps parameter names (``parameter_names``) to values;
    the SMR offset is checked about ``smr_prior``, the translation t as a vector."""
    out = []
    t = [values[n] for n in ("t_x", "t_y", "t_z") if n in values]
    if len(t) == 3 and np.linalg.norm(t) > BOUNDS["t"] * scale:
        out.append(f"tracker translation |t| = {np.linalg.norm(t):.1f} m (bound {BOUNDS['t'] * scale:g} m)")
    for name, v in values.items():
        kind = parameter_kind(name)
        if kind in ("t", "omega"):
            continue
        limit = BOUNDS[kind] * scale
        dev = v - float(smr_prior["xyz".index(name[-1])]) if kind == "smr" else v
        su, unit = _UNITS[kind]
        if kind == "compliance" and v < 0:
            out.append(f"{name} = {v:.3g} rad/N m is negative (a joint is not a negative spring)")
        elif abs(dev) > limit:
            what = f"{name} = {v * su:.4g} {unit}" + (f" ({dev * su:+.4g} {unit} from the tool file's)"
                                                      if kind == "smr" else "")
            out.append(f"{what} outside the bound +-{limit * su:.4g} {unit}")
    return out


def calibration_values(cal: Calibration) -> dict[str, float]:
    """A calibration's deltas and compliance by parameter name (for ``bound_violations``)."""
    out = {}
    for kind in DH_KINDS:
        for j, v in enumerate(getattr(cal, f"delta_{kind}")):
            out[f"delta_{kind}[{j + 1}]"] = float(v)
    for j, v in enumerate(cal.joint_compliance or ()):
        out[f"compliance[{j + 1}]"] = float(v)
    if cal.smr_tool is not None:
        out.update(zip(SMR_NAMES, map(float, cal.smr_tool)))
    if cal.T_tracker_base is not None:
        out.update(zip(("t_x", "t_y", "t_z"), (float(cal.T_tracker_base[i][3]) for i in range(3))))
    return out
