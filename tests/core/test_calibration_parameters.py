"""The calibration parameters' vocabulary (core.calibration_parameters): names in priority
order, their kinds and units, the physical bounds, a Calibration's values by name."""

from __future__ import annotations

import numpy as np

from fusionctl.core.calibration_parameters import (
    BOUNDS, MAX_BOUNDS_SCALE, TIME_SHIFT, bound_violations, calibration_values, format_parameter,
    parameter_kind, parameter_names,
)
from fusionctl.core.robot import Calibration


def test_parameter_names_in_priority_order():
    names = parameter_names()
    assert names[:9] == ("t_x", "t_y", "t_z", "omega_x", "omega_y", "omega_z", "smr_x", "smr_y", "smr_z")
    assert names[9:15] == tuple(f"delta_theta[{j}]" for j in range(1, 7))
    assert [parameter_kind(n) for n in names[9::6][:4]] == ["delta_theta", "delta_a", "delta_alpha", "delta_d"]
    assert names[-6:] == tuple(f"compliance[{j}]" for j in range(1, 7)) and len(names) == 39
    assert len(parameter_names(with_compliance=False)) == 33
    assert parameter_names(with_time_shift=True)[-1] == TIME_SHIFT
    assert {parameter_kind(n) for n in parameter_names(with_time_shift=True)} == \
        {"t", "omega", "smr", "delta_theta", "delta_a", "delta_alpha", "delta_d", "compliance", TIME_SHIFT}


def test_format_parameter_in_the_unit_a_reader_checks():
    assert format_parameter("delta_a[2]", 12.5e-6, 0.25e-6) == "delta_a[2] +12.50 +- 0.25 um"
    assert format_parameter("delta_theta[3]", -3e-6) == "delta_theta[3] -3.00 urad"
    assert format_parameter("smr_x", 0.0123) == "smr_x +12.300 mm"
    assert format_parameter(TIME_SHIFT, 1.4e-4) == "time_shift +0.140 ms"
    assert format_parameter("compliance[2]", 2e-6, 1e-7) == "compliance[2] 2e-06 +- 1e-07 rad/N m"


def test_bound_violations_and_calibration_values():
    cal = Calibration(robot="ur5e", delta_d=(0.0, 0.02, 0.0, 0.0, 0.0, 0.0), smr_tool=(0.0, 0.0, 0.2),
                      joint_compliance=(0.0, -1e-6, 0.0, 0.0, 0.0, 0.0))
    values = calibration_values(cal)
    assert values["delta_d[2]"] == 0.02 and values["smr_z"] == 0.2 and values["compliance[2]"] == -1e-6
    bad = bound_violations(values, smr_prior=np.array([0.0, 0.0, 0.18]))
    assert len(bad) == 2                                  # the SMR is 20 mm from its prior: inside
    assert any(b.startswith("delta_d[2] = 2e+04 um outside the bound +-1e+04 um") for b in bad)
    assert any("compliance[2]" in b and "negative" in b for b in bad)
    assert bound_violations({"delta_d[2]": 0.02}, smr_prior=np.zeros(3), scale=MAX_BOUNDS_SCALE) == []
    assert bound_violations({"t_x": BOUNDS["t"] + 1.0, "t_y": 0.0, "t_z": 0.0}, smr_prior=np.zeros(3))
