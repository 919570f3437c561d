"""The fusionctl.formats entry-point group: loading, problems, priority order, third-party formats."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import polars as pl
import pytest

from fusionctl import registry
from fusionctl.config import setting
from fusionctl.errors import ConfigError, DataError
from fusionctl.io import detect, formats, rosbag, rtde
from fusionctl.io.formats import Format, load
from fusionctl.io.stream import Stream

BUILT_IN = ["rtde", "xsens", "optical-daq", "tracker-csv", "tracker-points", "rosbag", "ipa-poses", "pose-csv"]


@dataclass(frozen=True)
class GreetOptions:
    rate_hz: float = setting(10.0, gt=0.0, unit="Hz", doc="rate")


def _read_greet(path: Path, kind: str, options: dict) -> Stream:
    table = pl.DataFrame({"t_ns": [0, 1]})
    return Stream(kind=kind, source=path, format="greet", options=options, report={}, table=table)


GREET = Format("greet", ("tracker",), "a test format: text starting with 'hello'", GreetOptions,
               read=_read_greet, looks_like=lambda head: head.startswith("hello"))


class FakeEntryPoint:
    """What registry.entry_points yields: name, value, load() and the registering package."""

    def __init__(self, name: str, obj=None, *, value: str = "", package: str = "", error: Exception | None = None):
        self.name, self.value, self._obj, self._error = name, value or f"fake.{name}:FORMAT", obj, error
        self.dist = SimpleNamespace(metadata={"Name": package}) if package else None

    def load(self):
        if self._error is not None:
            raise self._error
        return self._obj


_INSTALLED = tuple(registry.entry_points(registry.FORMATS))    # before any test replaces them


def built_in_entry_points() -> list:
    return list(_INSTALLED)


@pytest.fixture
def with_entry_points(monkeypatch):
    """Replace the installed entry points of the formats group by a list."""
    def install(eps):
        monkeypatch.setattr(registry, "entry_points",
                            lambda group: tuple(eps) if group == registry.FORMATS else ())
    return install


def test_built_in_formats_are_registered_in_detection_order():
    assert detect.formats().names() == BUILT_IN
    assert detect.formats().problems == {}
    assert detect.get("rtde") is rtde.FORMAT and detect.get("rosbag") is rosbag.FORMAT


def test_a_format_that_fails_to_import_is_reported_not_a_crash(with_entry_points, tmp_path):
    with_entry_points(built_in_entry_points() + [FakeEntryPoint("broken", error=ImportError("no module named x"))])
    fs = detect.formats()
    assert fs.names() == BUILT_IN
    assert fs.problems["broken"] == "cannot be imported from fake.broken:FORMAT: ImportError: no module named x"
    with pytest.raises(ConfigError, match="format 'broken' cannot be imported .*no module named x") as exc:
        detect.get("broken", key="devices.robot.format")
    assert exc.value.key == "devices.robot.format"
    f = tmp_path / "notes.txt"
    f.write_text("hello robot\n")
    with pytest.raises(DataError, match="format 'broken' cannot be imported"):
        detect.detect(f)
    assert [d["status"] for d in fs.describe()] == ["ok"] * len(BUILT_IN) + ["broken"]


def test_two_packages_registering_one_name_is_reported(with_entry_points):
    with_entry_points([FakeEntryPoint("greet", GREET, package="pkg-a"),
                       FakeEntryPoint("greet", GREET, value="other:GREET", package="pkg-b")])
    fs = detect.formats()
    assert "greet" not in fs.formats
    with pytest.raises(ConfigError, match="registered twice: by 'pkg-a' and 'pkg-b'; uninstall one"):
        detect.get("greet")


def test_the_same_registration_seen_twice_is_no_clash():
    ep = FakeEntryPoint("greet", GREET, package="pkg-a")
    assert load([ep, ep]).names() == ["greet"]


def test_an_entry_point_that_is_no_format_or_misnamed_is_reported():
    fs = load([FakeEntryPoint("thing", object()), FakeEntryPoint("hello", GREET)])
    assert fs.problems["thing"].startswith("is not a fusionctl Format")
    assert "another name than its Format's ('greet')" in fs.problems["hello"]


def test_an_invalid_format_object_fails_at_construction():
    with pytest.raises(TypeError, match="options must be a config dataclass"):
        Format("x", ("robot",), "", dict, read=_read_greet)
    with pytest.raises(TypeError, match="kinds must be a non-empty tuple"):
        Format("x", "robot", "", GreetOptions, read=_read_greet)


def test_a_third_party_format_is_detected_read_and_its_options_checked(with_entry_points, tmp_path):
    with_entry_points(built_in_entry_points() + [FakeEntryPoint("greet", GREET, package="fusionctl-greet")])
    f = tmp_path / "greeting.txt"
    f.write_text("hello tracker\n")
    assert detect.detect(f) == "greet"
    assert detect.read(f, "tracker", "greet").format == "greet"
    with pytest.raises(DataError, match="holds tracker data, not 'robot'"):
        detect.read(f, "robot", "greet")
    run_toml = "[devices.tracker]\nfile = 'greeting.txt'\n[devices.tracker.options]\nrate_hz = -1.0\n"
    with pytest.raises(ConfigError) as exc:
        detect.check_options("greet", "tracker", {"rate_hz": -1.0}, file="run.toml", text=run_toml)
    assert (exc.value.key, exc.value.line) == ("devices.tracker.options.rate_hz", 4)
    assert exc.value.message == "must be positive, got -1.0"


def test_priority_decides_between_formats_that_both_recognise_a_file(with_entry_points, tmp_path):
    f = tmp_path / "f.csv"
    f.write_text("timestamp,actual_q_0\n1,2\n")
    everything = Format("everything", ("robot",), "claims every text file", GreetOptions,
                        read=_read_greet, looks_like=lambda head: True)
    with_entry_points(built_in_entry_points() + [FakeEntryPoint("everything", everything)])
    assert detect.detect(f) == "rtde"              # default priority 100: after the built-ins
    first = Format("everything", ("robot",), "", GreetOptions, read=_read_greet, looks_like=lambda head: True,
                   priority=0)
    with_entry_points(built_in_entry_points() + [FakeEntryPoint("everything", first)])
    assert detect.detect(f) == "everything"
    assert detect.formats().names()[0] == "everything"


def test_a_container_is_recognised_before_any_text_is_decoded(with_entry_points, tmp_path):
    f = tmp_path / "blob.bin"
    f.write_bytes(b"BLOB\x00\x01\x02")
    blob = Format("blob", ("robot", "imu"), "a binary container", GreetOptions, read=_read_greet,
                  looks_like_file=lambda path: path.read_bytes().startswith(b"BLOB"),
                  kinds_in=lambda path: ["imu"])
    with pytest.raises(DataError, match="not a text file"):
        detect.detect(f)
    with_entry_points(built_in_entry_points() + [FakeEntryPoint("blob", blob)])
    assert detect.detect(f) == "blob"
    assert detect.kinds_of(f, "blob") == ("imu",)


def test_nothing_registered_says_how_to_register(with_entry_points):
    with_entry_points([])
    with pytest.raises(ConfigError, match="no raw formats are registered .*'fusionctl.formats'"):
        detect.get("rtde")


def test_installed_reuses_one_load_per_answer_of_the_registry():
    assert formats.installed() is formats.installed()


def test_a_distributions_name_and_version_are_parsed_once_per_process():
    """registry.distribution: every registry built reads a plugin's package; its METADATA is
    parsed once (until registry.refresh)."""
    class Dist:
        version = "1.2.3"
        reads = 0

        @property
        def metadata(self):
            Dist.reads += 1
            return {"Name": "fusionctl-acme"}

    ep = SimpleNamespace(name="acme", value="acme:Reader", dist=Dist())
    assert [registry.distribution(ep) for _ in range(3)] == [("fusionctl-acme", "1.2.3")] * 3
    assert Dist.reads == 1
    registry.refresh()
    assert registry.distribution(ep) == ("fusionctl-acme", "1.2.3") and Dist.reads == 2
    assert registry.distribution(SimpleNamespace(name="x", value="x:Y", dist=None)) == ("", "")
