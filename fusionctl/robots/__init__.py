"""Robot models, calibration files and tool descriptions shipped as TOML data.

``load_robot("ur5e")`` takes a built-in name or a path to a robot file of the same
shape; ``load_calibration(path)`` reads UR-style deltas; ``load_tool(name_or_path)``
reads a sensing-unit description. Errors name the file and the key.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from fusionctl.config import load_toml
from fusionctl.core.robot import (
    N_JOINTS, Calibration, DHTable, JointLimits, LinkInertial, OpticalSensor, RobotSpec, Tool,
    cylinder_inertia, pose_matrix,
)
from fusionctl.errors import ConfigError, unknown_choice

_HERE = resources.files(__name__)


def robot_names() -> list[str]:
    """Names of the built-in robot models."""
    return sorted(p.name[:-5] for p in _HERE.iterdir() if p.name.endswith(".toml"))


def tool_names() -> list[str]:
    return sorted(p.name[:-5] for p in (_HERE / "tools").iterdir() if p.name.endswith(".toml"))


def _resolve(name_or_path: str | Path, folder, names: list[str], kind: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{kind} file not found", file=p)
        return p
    if str(name_or_path) not in names:
        raise unknown_choice(kind, str(name_or_path), names)
    return Path(str(folder / f"{name_or_path}.toml"))


def _vector(table: dict, key: str, file: Path, n: int = N_JOINTS, section: str = "") -> tuple[float, ...]:
    full = f"{section}.{key}" if section else key
    if not isinstance(table, dict):
        raise ConfigError("expected a table", file=file, key=section or None)
    if key not in table:
        raise ConfigError("missing", file=file, key=full)
    value = table[key]
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"expected {n} numbers, got {value!r}", file=file, key=full) from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"expected {n} finite numbers, got {value!r}", file=file, key=full)
    return tuple(float(x) for x in arr)


def _section(doc: dict, key: str, file: Path) -> dict:
    sec = doc.get(key)
    if not isinstance(sec, dict):
        raise ConfigError("missing table", file=file, key=key)
    return sec


def load_robot(name_or_path: str | Path) -> RobotSpec:
    """A built-in robot by name (see ``robot_names()``) or a robot TOML file."""
    path = _resolve(name_or_path, _HERE, robot_names(), "robot")
    doc = load_toml(path)
    dh_t = _section(doc, "dh", path)
    dh = DHTable(
        a=_vector(dh_t, "a", path, section="dh"),
        d=_vector(dh_t, "d", path, section="dh"),
        alpha=_vector(dh_t, "alpha", path, section="dh"),
        theta_offset=_vector(dh_t, "theta_offset", path, section="dh") if "theta_offset" in dh_t
        else (0.0,) * N_JOINTS,
    )
    base = doc
    if "inherits_inertia" in doc:  # share inertials/limits with another model
        parent = doc["inherits_inertia"]
        if not isinstance(parent, str):
            raise ConfigError("expected a robot name or file", file=path, key="inherits_inertia")
        base = load_toml(_resolve(parent, _HERE, robot_names(), "robot"))
    inertia_t = _section(base, "inertia", path)
    masses = _vector(inertia_t, "mass_kg", path, section="inertia")
    coms = inertia_t.get("com_m")
    if not isinstance(coms, list) or len(coms) != N_JOINTS:
        raise ConfigError("expected 6 centres of mass [x, y, z]", file=path, key="inertia.com_m")
    radii = _vector(inertia_t, "cylinder_radius_m", path, section="inertia")
    lengths = _vector(inertia_t, "cylinder_length_m", path, section="inertia")
    axes = inertia_t.get("cylinder_axis", ["z"] * N_JOINTS)
    if not isinstance(axes, list) or len(axes) != N_JOINTS:
        raise ConfigError(f"expected {N_JOINTS} axes (x, y or z)", file=path, key="inertia.cylinder_axis")
    links = []
    for i in range(N_JOINTS):
        com = _vector({"c": coms[i]}, "c", path, n=3, section=f"inertia.com_m[{i}]")
        if axes[i] not in ("x", "y", "z"):
            raise ConfigError(f"axis must be x, y or z, got {axes[i]!r}", file=path, key="inertia.cylinder_axis")
        inertia = cylinder_inertia(masses[i], radii[i], lengths[i], axes[i])
        links.append(LinkInertial(mass=masses[i], com=com, inertia=tuple(map(tuple, inertia))))
    lim = _section(base, "limits", path)
    limits = JointLimits(
        q_min=_vector(lim, "q_min_rad", path, section="limits"),
        q_max=_vector(lim, "q_max_rad", path, section="limits"),
        qd_max=_vector(lim, "qd_max_rad_s", path, section="limits"),
        torque_max=_vector(lim, "torque_max_nm", path, section="limits"),
    )
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError("missing robot name", file=path, key="name")
    return RobotSpec(name=name, dh=dh, links=tuple(links), limits=limits,
                     description=doc.get("description", ""), source=doc.get("source", ""))


_CAL_KEYS = ("delta_theta", "delta_a", "delta_d", "delta_alpha")


def load_calibration(path: str | Path, *, robot: str | None = None) -> Calibration:
    """Read a calibration file. With ``robot`` given, a file for another robot is refused."""
    path = Path(path)
    doc = load_toml(path)
    allowed = {"robot", "source", "delta", "registration", "compliance", "poses"}   # poses: pose-table extras
    for key in doc:
        if key not in allowed:
            raise unknown_choice("calibration key", key, allowed, file=path)
    cal_robot = doc.get("robot")
    if not isinstance(cal_robot, str):
        raise ConfigError("missing robot name", file=path, key="robot")
    if robot is not None and cal_robot != robot:
        raise ConfigError(f"calibration is for robot '{cal_robot}', not '{robot}'", file=path, key="robot")
    delta = _section(doc, "delta", path)
    for key in delta:
        if key not in ("theta", "a", "d", "alpha"):
            raise unknown_choice("calibration delta", key, ("theta", "a", "d", "alpha"), file=path)
    kw: dict[str, Any] = {k: _vector(delta, k.removeprefix("delta_"), path, section="delta")
                          if k.removeprefix("delta_") in delta else (0.0,) * N_JOINTS for k in _CAL_KEYS}
    reg = doc.get("registration")
    if reg is not None:
        if not isinstance(reg, dict):
            raise ConfigError("expected a table", file=path, key="registration")
        try:
            T = np.asarray(reg.get("T_tracker_base"), dtype=float)
        except (TypeError, ValueError):
            T = np.empty(0)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ConfigError("expected a 4x4 matrix", file=path, key="registration.T_tracker_base")
        kw["T_tracker_base"] = tuple(map(tuple, T))
        kw["smr_tool"] = _vector(reg, "smr_tool_m", path, n=3, section="registration")
    comp = doc.get("compliance")
    if comp is not None:
        kw["joint_compliance"] = _vector(comp, "rad_per_nm", path, section="compliance")
    cal = Calibration(robot=cal_robot, source=doc.get("source", ""), **kw)
    check_plausible(cal, path)
    return cal


def check_plausible(cal: Calibration, path: Path | None = None) -> None:
    """Refuse (ConfigError naming the key) values no robot has: beyond the widest bounds
    `fusionctl calibrate` may write (core.calibration_parameters.BOUNDS x MAX_BOUNDS_SCALE), or a
    negative compliance. What every calibration file read passes, and what calibrate
    checks before it writes one."""
    from fusionctl.core.calibration_parameters import (MAX_BOUNDS_SCALE, bound_violations, calibration_values,
                                                       parameter_kind)

    values = calibration_values(cal)
    bad = bound_violations(values, smr_prior=np.zeros(3), scale=MAX_BOUNDS_SCALE)
    if not bad:
        return
    keys = {"compliance": "compliance.rad_per_nm", "smr": "registration.smr_tool_m",
            "t": "registration.T_tracker_base"}
    first = next(n for n in values if bound_violations({n: values[n]} if parameter_kind(n) != "t" else
                                                       {k: values[k] for k in ("t_x", "t_y", "t_z")},
                                                       smr_prior=np.zeros(3), scale=MAX_BOUNDS_SCALE))
    kind = parameter_kind(first)
    key = keys.get(kind, f"delta.{kind.removeprefix('delta_')}")
    raise ConfigError("implausible calibration: " + "; ".join(bad), file=path, key=key)


def calibration_to_toml(cal: Calibration) -> str:
    """The TOML text of a calibration file (the inverse of ``load_calibration``)."""
    doc: dict[str, Any] = {"robot": cal.robot, "source": cal.source, "delta": {
        k.removeprefix("delta_"): list(getattr(cal, k)) for k in _CAL_KEYS}}
    if cal.T_tracker_base is not None:
        doc["registration"] = {"T_tracker_base": [list(r) for r in cal.T_tracker_base],
                               "smr_tool_m": list(cal.smr_tool or (0.0, 0.0, 0.0))}
    if cal.joint_compliance is not None:
        doc["compliance"] = {"rad_per_nm": list(cal.joint_compliance)}
    header = ("# fusionctl calibration file: UR-style DH deltas added to the nominal table\n"
              "# (theta [rad], a [m], d [m], alpha [rad], one entry per joint).\n")
    return header + tomli_w.dumps(doc)


def tool_file(name_or_path: str | Path) -> Path:
    """The file a tool name (shipped) or path stands for."""
    return _resolve(name_or_path, _HERE / "tools", tool_names(), "tool")


def load_tool(name_or_path: str | Path = "sensing-unit") -> Tool:
    """A sensing-unit description by built-in name or path."""
    path = _resolve(name_or_path, _HERE / "tools", tool_names(), "tool")
    doc = load_toml(path)

    def pose(key: str) -> np.ndarray:
        sec = _section(doc, key, path)
        return pose_matrix(_vector(sec, "xyz_m", path, n=3, section=key),
                           _vector(sec, "rpy_rad", path, n=3, section=key) if "rpy_rad" in sec else (0, 0, 0))

    optical = []
    if not isinstance(doc.get("optical", []), list):
        raise ConfigError("expected [[optical]] tables", file=path, key="optical")
    for i, sec in enumerate(doc.get("optical", [])):
        axis = np.asarray(_vector(sec, "axis_tool", path, n=3, section=f"optical[{i}]"))
        norm = np.linalg.norm(axis)
        if norm < 1e-9:
            raise ConfigError("axis must not be zero", file=path, key=f"optical[{i}].axis_tool")
        optical.append(OpticalSensor(name=str(sec.get("name", f"os{i + 1}")),
                                     xyz=_vector(sec, "xyz_m", path, n=3, section=f"optical[{i}]"),
                                     axis=tuple(axis / norm)))
    smr = _vector(_section(doc, "smr", path), "xyz_m", path, n=3, section="smr")
    mass = doc.get("mass_kg", 0.0)
    if isinstance(mass, bool) or not isinstance(mass, (int, float)) or not 0 <= mass < float("inf"):
        raise ConfigError(f"expected a mass in kg, got {mass!r}", file=path, key="mass_kg")
    com = _vector(doc, "com_m", path, n=3) if "com_m" in doc else (0.0, 0.0, 0.0)
    return Tool(name=str(doc.get("name", path.stem)), T_flange_tool=pose("tcp"), T_tool_imu=pose("imu"),
                optical=tuple(optical), smr_tool=smr, mass=float(mass),
                com_flange=com,
                description=str(doc.get("description", "")))
