"""The run directory of DESIGN.md and its ``run.toml``.

    <run>/run.toml, raw/, streams/, aligned/, timing.json, estimates/, evaluation/, report/
    <run>/truth/truth.parquet, truth/simulation.toml   (simulated runs: for scoring only)

The truth of a simulated run lives apart from run.toml, which carries no physics: only
scoring (the evaluate stage's truth reading, the report, benchmarks and tests) opens
``truth/``. An older run folder with ``truth.parquet`` at its top level and a
``[simulation]`` table in run.toml is still read: the table is dropped from what estimators
see (``RunInfo.raw``) and the truth is found at the old place, with a deprecation note.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from fusionctl.config import key_line, load_toml
from fusionctl.errors import ConfigError, nearest
from fusionctl.io.atomic import write_text

DEVICE_NAMES = ("robot", "imu", "optical", "tracker")
TRUTH_DIR = "truth"
LEGACY_TRUTH = "truth.parquet"
_DEPRECATION_NOTED: set[Path] = set()


def _note_deprecated(path: Path, what: str) -> None:
    if path not in _DEPRECATION_NOTED:
        _DEPRECATION_NOTED.add(path)
        print(f"warning: {path}: {what} (written by fusionctl before the truth was kept apart); it is read as "
              "before, but simulate the run again to get truth/ and a run.toml without physics.", file=sys.stderr)


@dataclass(frozen=True)
class Device:
    """One raw file of a run: which device wrote it and in which format."""

    name: str
    file: Path               # absolute
    format: str              # reader name, or "auto"
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RunInfo:
    """The parsed ``run.toml``. Unknown top-level tables are kept in ``extra``."""

    root: Path
    path: str
    feed_mm_s: float | None
    repetition: int
    robot: str
    calibration: Path | None
    tool: str
    seed: int | None
    simulated: bool
    devices: dict[str, Device]
    timing: dict[str, Any]
    raw: dict[str, Any]

    @property
    def name(self) -> str:
        return self.root.name

    def model_ref(self, value: str) -> str | Path:
        """What to load for run.toml's ``robot``/``tool`` value: a file named relative to the
        run folder when there is one, else the value (a shipped model's name, or a path as given)."""
        local = self.root / value
        return local if local.is_file() else value


class RunDir:
    """Paths of one run directory."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    run_toml = property(lambda self: self.root / "run.toml")
    raw = property(lambda self: self.root / "raw")
    streams = property(lambda self: self.root / "streams")
    aligned = property(lambda self: self.root / "aligned")
    timing = property(lambda self: self.root / "timing.json")
    estimates = property(lambda self: self.root / "estimates")
    evaluation = property(lambda self: self.root / "evaluation")
    report = property(lambda self: self.root / "report")
    truth_dir = property(lambda self: self.root / TRUTH_DIR)
    simulation_toml = property(lambda self: self.root / TRUTH_DIR / "simulation.toml")

    @property
    def truth(self) -> Path:
        """The simulator's truth table, for scoring only: ``truth/truth.parquet``; in an older
        folder that has only a top-level ``truth.parquet``, that one (with a deprecation note)."""
        new = self.root / TRUTH_DIR / "truth.parquet"
        legacy = self.root / LEGACY_TRUTH
        if not new.exists() and legacy.is_file():
            _note_deprecated(legacy, "truth.parquet at the top of the run folder")
            return legacy
        return new

    def truth_realism(self) -> str | None:
        """For scoring: the world the truth comes from ("matched" or "held-out", the simulator's
        ``realism``), None for a run without truth. Older folders, from before held-out physics,
        were all matched."""
        if not self.truth.is_file():
            return None
        if not self.simulation_toml.is_file():
            return "matched"
        sim = load_toml(self.simulation_toml).get("simulation", {})
        return str(sim.get("realism", "matched")) if isinstance(sim, dict) else "matched"

    def relative(self, path: Path) -> str:
        """``path`` relative to the run folder (POSIX), or its name when it lies outside."""
        try:
            return path.resolve().relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return path.name

    def stream(self, name: str) -> Path:
        return self.streams / f"{name}.parquet"

    def aligned_stream(self, name: str) -> Path:
        return self.aligned / f"{name}.parquet"

    def estimate(self, name: str) -> Path:
        return self.estimates / f"{name}.parquet"

    def info(self) -> RunInfo:
        return read_run_toml(self.root)


_KNOWN_KEYS = ("path", "feed_mm_s", "repetition", "robot", "calibration", "tool", "seed",
               "simulated", "devices", "timing", "fusionctl_version", "description", "simulation")
_DEVICE_KEYS = ("file", "format", "options")
DEFAULT_TOOL = "sensing-unit"


def _unknown_key(key: str, valid: tuple[str, ...], *, file: Path, text: str, section: str = "") -> ConfigError:
    """The error for a key run.toml does not know: its line and the nearest valid key."""
    hint = nearest(key, valid)
    tip = f" Did you mean '{hint}'?" if hint else ""
    full = f"{section}.{key}" if section else key
    line = key_line(text, section, key)
    if line is None or (section and line == key_line(text, section, None)):
        # a table [key.sub] (or a key only seen as part of a sub-table's name)
        line = next((i + 1 for i, ln in enumerate(text.splitlines())
                     if ln.strip().lstrip("[").startswith(f"{full}.") or ln.strip().strip("[]") == full), line)
    where = f"[{section}]" if section else "run.toml"
    return ConfigError(f"unknown key in {where}; valid keys: {', '.join(valid)}.{tip}",
                       file=file, key=full, line=line)


def read_run_toml(root: str | Path) -> RunInfo:
    """Parse and check ``<root>/run.toml``; errors name the file and key."""
    root = Path(root)
    file = root / "run.toml"
    if not file.is_file():
        raise ConfigError("not a run directory (no run.toml)", file=root)
    doc = load_toml(file)
    text = file.read_text(encoding="utf-8")
    for key in doc:
        if key not in _KNOWN_KEYS:
            raise _unknown_key(key, _KNOWN_KEYS, file=file, text=text)
    if "simulated" in doc and not isinstance(doc["simulated"], bool):
        raise ConfigError(f"expected true or false, got {doc['simulated']!r}", file=file, key="simulated",
                          line=key_line(text, "", "simulated"))
    for key in ("path", "robot"):
        if not isinstance(doc.get(key), str) or not doc[key]:
            raise ConfigError("missing or not a string", file=file, key=key)
    feed = doc.get("feed_mm_s")
    if feed is not None and (isinstance(feed, bool) or not isinstance(feed, (int, float)) or not feed > 0
                             or feed == float("inf")):
        raise ConfigError(f"feed must be a positive number, got {feed!r}", file=file, key="feed_mm_s")
    devices: dict[str, Device] = {}
    dev_t = doc.get("devices", {})
    if not isinstance(dev_t, dict):
        raise ConfigError("expected a table", file=file, key="devices")
    for name, spec in dev_t.items():
        if not isinstance(spec, dict) or not isinstance(spec.get("file"), str):
            raise ConfigError("expected a table with a 'file' string", file=file, key=f"devices.{name}")
        for key in spec:
            if key not in _DEVICE_KEYS:
                raise _unknown_key(key, _DEVICE_KEYS, file=file, text=text, section=f"devices.{name}")
        raw_file = (root / spec["file"]).resolve()
        if not raw_file.is_relative_to(root.resolve()):
            raise ConfigError("raw files must lie inside the run directory", file=file, key=f"devices.{name}.file")
        if not isinstance(spec.get("format", "auto"), str):
            raise ConfigError("expected a format name", file=file, key=f"devices.{name}.format")
        if not isinstance(spec.get("options", {}), dict):
            raise ConfigError("expected a table of reader options", file=file, key=f"devices.{name}.options")
        devices[name] = Device(name=name, file=raw_file, format=str(spec.get("format", "auto")),
                               options=dict(spec.get("options", {})))
    cal = doc.get("calibration") or None
    cal_path = None
    if cal is not None:
        if not isinstance(cal, str):
            raise ConfigError("expected a file path", file=file, key="calibration")
        cal_path = (root / cal).resolve()
    rep = doc.get("repetition", 1)
    if isinstance(rep, bool) or not isinstance(rep, int):
        raise ConfigError(f"expected an integer, got {rep!r}", file=file, key="repetition")
    seed = doc.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ConfigError(f"expected an integer, got {seed!r}", file=file, key="seed")
    for key, kind in (("tool", str), ("timing", dict)):
        if key in doc and not isinstance(doc[key], kind):
            raise ConfigError("expected a tool name or file" if kind is str else "expected a table",
                              file=file, key=key)
    return RunInfo(root=root, path=doc["path"], feed_mm_s=float(feed) if feed is not None else None,
                   repetition=rep, robot=doc["robot"], calibration=cal_path,
                   tool=str(doc.get("tool", DEFAULT_TOOL)), seed=doc.get("seed"),
                   simulated=doc.get("simulated", False), devices=devices,
                   timing=dict(doc.get("timing", {})), raw=_without_physics(doc, file))


def _without_physics(doc: dict[str, Any], file: Path) -> dict[str, Any]:
    """run.toml as estimators may see it: an old ``[simulation]`` table (the simulator's
    physics) is dropped, with a deprecation note."""
    if "simulation" not in doc:
        return doc
    _note_deprecated(file, "run.toml has a [simulation] table; estimators no longer see it")
    return {k: v for k, v in doc.items() if k != "simulation"}


def write_run_toml(root: str | Path, doc: dict[str, Any]) -> None:
    """Write ``run.toml`` atomically (keys sorted for byte-identical output)."""
    write_text(Path(root) / "run.toml", tomli_w.dumps(doc))
