"""config.setting: one field helper whose constraints build_config checks, naming the key."""

from __future__ import annotations

from dataclasses import dataclass, fields

import pytest

from fusionctl.config import build_config, field_info, setting
from fusionctl.errors import ConfigError


@dataclass(frozen=True)
class Example:
    rate_hz: float | None = setting(None, gt=0.0, le=1000.0, unit="Hz", doc="output rate")
    window_s: float = setting(1.0, ge=0.1, le=10.0, unit="s", doc="window")
    factor: float = setting(1.5, gt=1.0, unit="1", doc="a multiple")
    noise: tuple[float, ...] = setting((1.0, 2.0), ge=0.0, doc="std per axis")
    side: str = setting("motor", choices=("motor", "output"), doc="which side")
    names: list[str] = setting([], doc="columns")
    plain: int = setting(3, source="stated")
    count: int = setting(2, gt=0)
    offset_s: float = setting(1.0, ge=0.0, le=5.0, unit="s")


def error_of(**values) -> ConfigError:
    with pytest.raises(ConfigError) as exc:
        build_config(Example, values)
    return exc.value


def test_defaults_and_values_inside_the_constraints_pass():
    cfg = build_config(Example, {"rate_hz": 1000, "window_s": 0.1, "noise": [0.0, 3.0], "side": "output"})
    assert (cfg.rate_hz, cfg.window_s, cfg.noise, cfg.side) == (1000.0, 0.1, (0.0, 3.0), "output")
    assert build_config(Example).rate_hz is None          # None: an optional value left unset


@pytest.mark.parametrize("values, key, message", [
    ({"rate_hz": 0.0}, "rate_hz", "must be a number above 0 and at most 1000 Hz, got 0.0"),
    ({"rate_hz": float("nan")}, "rate_hz", "must be a number above 0 and at most 1000 Hz, got nan"),
    ({"window_s": 20.0}, "window_s", "must lie in [0.1, 10] s, got 20.0"),
    ({"factor": 1.0}, "factor", "must be a number above 1, got 1.0"),          # unit "1" is not spelt out
    ({"noise": [1.0, -2.0]}, "noise", "must not be negative, got [1.0, -2.0]"),    # a lone 0: a sign
    ({"count": 0}, "count", "must be positive, got 0"),
    ({"offset_s": 6.0}, "offset_s", "must be a number at least 0 and at most 5 s, got 6.0"),
    ({"side": "outpt"}, "side", "unknown side 'outpt'; valid choices: motor, output. Did you mean 'output'?"),
])
def test_a_broken_constraint_names_the_key(values, key, message):
    exc = error_of(**values)
    assert (exc.key, exc.message) == (key, message)


def test_the_first_broken_field_in_field_order_is_named():
    assert error_of(side="x", rate_hz=-1.0).key == "rate_hz"


def test_metadata_keys_are_those_of_unit_and_doc_plus_constraints_only_when_given():
    meta = {f.name: dict(f.metadata) for f in fields(Example)}
    assert meta["plain"] == {"unit": "", "doc": "", "source": "stated"}
    assert meta["rate_hz"] == {"unit": "Hz", "doc": "output rate", "gt": 0.0, "le": 1000.0}
    assert meta["side"]["choices"] == ("motor", "output")
    info = {f["name"]: f for f in field_info(Example)}
    assert info["window_s"]["ge"] == 0.1 and "choices" not in info["window_s"]
    assert info["names"]["default"] == []


def test_a_list_default_is_not_shared():
    a, b = Example(), Example()
    assert a.names == [] and a.names is not b.names


def _simulate(section: str, values: dict) -> dict:
    return {"simulate": {"runs": [{"path": "triangle", "feed_mm_s": 150.0}], section: values}}


def test_simulator_parameters_declare_their_ranges_as_constraints():
    from fusionctl.sim import parameters, spec

    assert spec.SECTIONS is parameters.SECTIONS and spec.HeldOutConfig is parameters.HeldOutConfig
    meta = {f.name: f.metadata for f in fields(parameters.ClockConfig)}
    assert (meta["offset_max_s"]["ge"], meta["offset_max_s"]["le"], meta["offset_max_s"]["unit"]) == (0.0, 5.0, "s")
    with pytest.raises(ConfigError) as exc:
        spec.parse_simulate(_simulate("clocks", {"offset_max_s": 9.0}), file="p.toml")
    assert (exc.value.file, exc.value.key) == ("p.toml", "simulate.clocks.offset_max_s")
    assert exc.value.message == "must be a number at least 0 and at most 5 s, got 9.0"
    with pytest.raises(ConfigError, match="unknown encoder_side 'outptu'; valid choices: motor, output. "
                                          "Did you mean 'output'?"):
        spec.parse_simulate(_simulate("held_out", {"encoder_side": "outptu"}))
    with pytest.raises(ConfigError, match=r"must not be negative, got \[-1.0, 2.0, 1.5, 0.6, 0.6, 0.6\]"):
        spec.parse_simulate(_simulate("joints", {"friction_coulomb_nm": [-1.0, 2.0, 1.5, 0.6, 0.6, 0.6]}))
