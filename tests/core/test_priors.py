"""No shared priors (issue 15, item 2): no default of a built-in estimator equals a default
parameter of the simulator, by construction. A default must come from the literature, a
datasheet or a tuning on a separate tuning campaign (docs/ekf.md "Tuning"), never from the
simulator's own numbers."""

from __future__ import annotations

import dataclasses
import importlib
import math
import tomllib
from pathlib import Path

from fusionctl.sim.spec import SECTIONS

ROOT = Path(__file__).resolve().parents[2]
# switch values (off, identity, a sign) say nothing about the world
TRIVIAL = {0.0, 1.0, -1.0}


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _numbers(value) -> list[float]:
    values = value if isinstance(value, tuple) else (value,)
    return [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]


def _unit(f: dataclasses.Field) -> str:
    return str(f.metadata.get("unit", "")).replace(" ", "")


def simulator_defaults() -> dict[tuple[str, float], list[str]]:
    """(unit, value) -> the simulator parameters with that default."""
    out: dict[tuple[str, float], list[str]] = {}
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            for v in _numbers(_default(f)):
                out.setdefault((_unit(f), v), []).append(f"[simulate.{section}] {f.name}")
    return out


def estimator_configs() -> dict[str, type]:
    """Every built-in estimator's Config, from the entry points in pyproject.toml."""
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    out = {}
    for name, target in doc["project"]["entry-points"]["fusionctl.estimators"].items():
        module, cls = target.split(":")
        out[name] = getattr(importlib.import_module(module), cls).Config
    return out


def shared_priors(configs: dict[str, type], sim: dict[tuple[str, float], list[str]]) -> list[str]:
    """Estimator defaults equal (in value and unit) to a simulator default."""
    hits = []
    for name, cls in configs.items():
        for f in dataclasses.fields(cls):
            for v in _numbers(_default(f)):
                if v in TRIVIAL or math.isnan(v):
                    continue
                for where in sim.get((_unit(f), v), []):
                    hits.append(f"{name}.{f.name} = {v!r} is {where}'s default")
    return sorted(set(hits))


def test_no_estimator_default_equals_a_simulator_parameter():
    configs = estimator_configs()
    assert {"rpd", "fk", "complementary", "ekf", "ekf-elastic"} <= set(configs)
    hits = shared_priors(configs, simulator_defaults())
    assert not hits, "shared priors:\n" + "\n".join(hits)


def test_the_check_catches_a_shared_prior():
    """The comparison is not vacuous: the old ekf-elastic damping ratio and Table 2 R are caught."""
    from fusionctl.estimators import param

    @dataclasses.dataclass(frozen=True)
    class Old:
        joint_damping_ratio: float = param(0.07)
        sigma_encoder_rad: tuple[float, ...] = param((2.3678e-5, 1e-3), unit="rad")
        sigma_imu_m_s2: tuple[float, ...] = param((0.0116105,), unit="m/s^2")
        gain: float = param(1.0)                       # a switch value: not a prior

    hits = shared_priors({"old": Old}, simulator_defaults())
    assert any("joint_damping_ratio" in h and "[simulate.joints] damping_ratio" in h for h in hits)
    assert any("sigma_encoder_rad" in h and "noise_rad" in h for h in hits)
    assert any("sigma_imu_m_s2" in h and "acc_noise_m_s2" in h for h in hits)
    assert not any("gain" in h for h in hits)
