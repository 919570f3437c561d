"""The ``[simulate]`` table of a pipeline file: the campaign's runs, seed and realism, and its
physics (the typed configs of :mod:`fusionctl.sim.parameters`, re-exported here). A pipeline
sets any of them:

    [simulate]
    seed = 2024
    [[simulate.runs]]
    path = "triangle"
    feed_mm_s = 150.0
    repetitions = 6
    [simulate.optical]
    decorrelation_speed_m_s = 1.0

Unknown keys are refused with the nearest valid key named (ConfigError, exit 2).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusionctl.config import build_config, load_toml
from fusionctl.core.paths import PATH_NAMES
from fusionctl.errors import ConfigError, nearest, unknown_choice
from fusionctl.robots import load_robot, load_tool
from fusionctl.sim.parameters import (
    ARCMIN,
    ENCODER_SIDES,
    G0,
    LENGTHS,
    MATCHED,
    REALISM_PRESETS,
    SECTIONS,
    TABLE2_ENCODER_RAD,
    TABLE2_IMU_M_S2,
    ClockConfig,
    EncoderConfig,
    HeldOutConfig,
    ImuConfig,
    JointConfig,
    OpticalConfig,
    PathConfig,
    ServoConfig,
    TrackerConfig,
    TruthConfig,
)

_TOP_KEYS = ("seed", "realism", "runs", *SECTIONS)


@dataclass(frozen=True)
class RunGroup:
    """One ``[[simulate.runs]]`` entry: a path at a feed, repeated."""

    path: str
    feed_mm_s: float
    repetitions: int = 1


@dataclass(frozen=True)
class RunSpec:
    """One run of a campaign."""

    name: str
    path: str
    feed_mm_s: float
    repetition: int


@dataclass(frozen=True)
class SimulateSpec:
    """A parsed campaign: which runs, with which robot, seed and physics."""

    name: str
    robot: str
    tool: str
    seed: int
    runs: tuple[RunGroup, ...]
    path: PathConfig = field(default_factory=PathConfig)
    truth: TruthConfig = field(default_factory=TruthConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    joints: JointConfig = field(default_factory=JointConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    optical: OpticalConfig = field(default_factory=OpticalConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    clocks: ClockConfig = field(default_factory=ClockConfig)
    held_out: HeldOutConfig = MATCHED
    realism: str = "matched"
    source: str | None = None          # the pipeline file, when parsed from one
    source_text: str | None = None     # its text, copied to <out>/pipeline.toml

    def run_specs(self) -> list[RunSpec]:
        """Every run, named ``<path>_f<feed>_r<NN>``, in pipeline order."""
        out = []
        for g in self.runs:
            for rep in range(1, g.repetitions + 1):
                out.append(RunSpec(run_name(g.path, g.feed_mm_s, rep), g.path, g.feed_mm_s, rep))
        return out

    def physics(self) -> dict[str, Any]:
        """The physical parameters as plain data (truth/simulation.toml). The held-out sources
        appear only when one is on, so a ``matched`` world hashes as it did before they existed."""
        out = {name: {k: v for k, v in dataclasses.asdict(getattr(self, name)).items() if v is not None}
               for name in SECTIONS if name != "held_out"}
        if self.held_out.active():
            out["held_out"] = dataclasses.asdict(self.held_out)
        return out


def run_name(path: str, feed_mm_s: float, repetition: int) -> str:
    return f"{path}_f{feed_mm_s:g}_r{repetition:02d}"


def _check_feed(feed: Any, *, file=None, key: str) -> float:
    if isinstance(feed, bool) or not isinstance(feed, (int, float)) or not math.isfinite(feed):
        raise ConfigError(f"feed must be a number in mm/s, got {feed!r}.", file=file, key=key)
    if feed <= 0:
        raise ConfigError(f"feed must be positive (mm/s), got {feed!r}.", file=file, key=key)
    return float(feed)


def check_path(path: Any, *, file=None, key: str = "path") -> str:
    if not isinstance(path, str):
        raise ConfigError(f"path must be a string, got {path!r}; valid choices: {', '.join(PATH_NAMES)}.",
                          file=file, key=key)
    if path not in PATH_NAMES:
        raise unknown_choice("path", path, PATH_NAMES, file=file, key=key)
    return path


def _run_groups(runs: Any, file) -> tuple[RunGroup, ...]:
    if not isinstance(runs, list) or not runs:
        raise ConfigError("expected one or more [[simulate.runs]] tables with path and feed_mm_s.",
                          file=file, key="simulate.runs")
    groups = []
    for i, entry in enumerate(runs):
        where = f"simulate.runs[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError("expected a table with path, feed_mm_s and repetitions.", file=file, key=where)
        for key in entry:
            if key not in ("path", "feed_mm_s", "repetitions"):
                hint = nearest(key, ("path", "feed_mm_s", "repetitions"))
                tip = f" Did you mean '{hint}'?" if hint else ""
                raise ConfigError(f"unknown key; valid keys: path, feed_mm_s, repetitions.{tip}",
                                  file=file, key=f"{where}.{key}")
        if "path" not in entry:
            raise ConfigError(f"missing; valid choices: {', '.join(PATH_NAMES)}.", file=file, key=f"{where}.path")
        path = check_path(entry["path"], file=file, key=f"{where}.path")
        if "feed_mm_s" not in entry:
            raise ConfigError("missing (the feed in mm/s).", file=file, key=f"{where}.feed_mm_s")
        feed = _check_feed(entry["feed_mm_s"], file=file, key=f"{where}.feed_mm_s")
        reps = entry.get("repetitions", 1)
        if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
            raise ConfigError(f"repetitions must be a positive integer, got {reps!r}.", file=file,
                              key=f"{where}.repetitions")
        groups.append(RunGroup(path, feed, reps))
    names = [run_name(g.path, g.feed_mm_s, 1) for g in groups]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(f"path '{groups[i].path}' at {groups[i].feed_mm_s:g} mm/s is listed twice; "
                              "merge the entries and raise repetitions.", file=file, key=f"simulate.runs[{i}]")
    return tuple(groups)


def _section(cls: type, values: Any, name: str, file) -> Any:
    """The config ``cls`` of ``[simulate.<name>]``: types and ranges checked by build_config (the
    fields' constraints), then what one field's range cannot say. ConfigError naming file and key."""
    if not isinstance(values, dict):
        raise ConfigError("expected a table.", file=file, key=f"simulate.{name}")
    try:
        cfg = build_config(cls, values, source=f"[simulate.{name}]")
    except ConfigError as exc:
        raise ConfigError(exc.message, file=file, key=f"simulate.{name}.{exc.key}" if exc.key else
                          f"simulate.{name}") from None
    for f in dataclasses.fields(cls):
        value = getattr(cfg, f.name)
        key = f"simulate.{name}.{f.name}"
        if f.name in LENGTHS and len(value) != LENGTHS[f.name]:
            raise ConfigError(f"expected {LENGTHS[f.name]} numbers, got {list(value)!r}.", file=file, key=key)
        if value is None or isinstance(value, str):
            continue
        numbers = value if isinstance(value, tuple) else (value,)
        if not all(math.isfinite(v) for v in numbers):
            raise ConfigError(f"expected finite numbers, got {value!r}.", file=file, key=key)
    if cls is HeldOutConfig and any(lo > hi for lo, hi in zip(cfg.torque_low_nm, cfg.torque_high_nm)):
        raise ConfigError("torque_low_nm must not exceed torque_high_nm on any joint.", file=file,
                          key=f"simulate.{name}.torque_low_nm")
    if cls is ImuConfig and not re.fullmatch(r"[0-9A-Fa-f]{8}", cfg.device_id):
        raise ConfigError(f"expected 8 hexadecimal digits (it names the file MT_<id>-000.txt), got "
                          f"{cfg.device_id!r}.", file=file, key=f"simulate.{name}.device_id")
    if cls is TrackerConfig and not (cfg.distance_m[0] <= cfg.distance_m[1]):
        raise ConfigError(f"expected [min, max] with 0 < min <= max, got {list(cfg.distance_m)!r}.",
                          file=file, key=f"simulate.{name}.distance_m")
    return cfg


def parse_simulate(doc: dict[str, Any], *, file: str | Path | None = None, seed: int | None = None,
                   defaults: dict[str, Any] | None = None) -> SimulateSpec:
    """The typed spec of a pipeline document's ``[simulate]`` table (plus its robot and tool).

    ``seed`` overrides ``simulate.seed``. Errors are ConfigError naming the file and key.
    """
    sim = doc.get("simulate")
    if sim is None:
        raise ConfigError("has no [simulate] table; add one with [[simulate.runs]] entries.", file=file)
    if not isinstance(sim, dict):
        raise ConfigError("expected a table.", file=file, key="simulate")
    for key in sim:
        if key not in _TOP_KEYS:
            hint = nearest(key, _TOP_KEYS)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown key in [simulate]; valid keys: {', '.join(_TOP_KEYS)}.{tip}",
                              file=file, key=f"simulate.{key}")
    robot = doc.get("robot", "ur5e")
    tool = doc.get("tool", "sensing-unit")
    for key, value in (("robot", robot), ("tool", tool)):
        if not isinstance(value, str) or not value:
            raise ConfigError(f"expected a model name, got {value!r}.", file=file, key=key)
    for key, loader, value in (("robot", load_robot, robot), ("tool", load_tool, tool)):
        try:
            loader(value)
        except ConfigError as exc:
            if exc.file is None:   # an unknown built-in name: say where it was asked for
                raise ConfigError(exc.message, file=file, key=key) from None
            raise
    if seed is None:
        seed = sim.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}.", file=file, key="simulate.seed")
    realism = sim.get("realism", "matched")
    if not isinstance(realism, str) or realism not in REALISM_PRESETS:
        if not isinstance(realism, str):
            raise ConfigError(f"expected one of {', '.join(REALISM_PRESETS)}, got {realism!r}.", file=file,
                              key="simulate.realism")
        raise unknown_choice("realism", realism, REALISM_PRESETS, file=file, key="simulate.realism")
    sections = {}
    for sec, cls in SECTIONS.items():
        values = sim.get(sec, {})
        if cls is HeldOutConfig and realism == "matched" and isinstance(values, dict):
            values = {**{k: v for k, v in dataclasses.asdict(MATCHED).items() if k not in values}, **values}
        sections[sec] = _section(cls, values, sec, file)
    name = doc.get("name", Path(file).stem if file else "simulate")
    return SimulateSpec(name=str(name), robot=robot, tool=tool, seed=seed, realism=realism,
                        runs=_run_groups(sim.get("runs"), file), source=str(file) if file else None, **sections)


def load_simulate_spec(pipeline: str | Path, *, seed: int | None = None) -> SimulateSpec:
    """Parse the ``[simulate]`` table of the pipeline file ``pipeline``."""
    pipeline = Path(pipeline)
    doc = load_toml(pipeline)
    spec = parse_simulate(doc, file=pipeline, seed=seed)
    return dataclasses.replace(spec, source_text=pipeline.read_text(encoding="utf-8"))


def single_path_spec(path: str, feed_mm_s: float, repetitions: int = 1, *, seed: int = 0,
                     robot: str = "ur5e", tool: str = "sensing-unit",
                     overrides: dict[str, Any] | None = None) -> SimulateSpec:
    """The spec of ``fusionctl simulate --path P --feed F --reps N`` (CLI values checked)."""
    check_path(path, key="--path")
    _check_feed(feed_mm_s, key="--feed")
    if isinstance(repetitions, bool) or not isinstance(repetitions, int) or repetitions < 1:
        raise ConfigError(f"repetitions must be a positive integer, got {repetitions!r}.", key="--reps")
    sim: dict[str, Any] = {"seed": seed, "runs": [{"path": path, "feed_mm_s": float(feed_mm_s),
                                                  "repetitions": repetitions}]}
    for k, v in (overrides or {}).items():
        sim[k] = v
    return parse_simulate({"name": "simulate", "robot": robot, "tool": tool, "simulate": sim})


def apply_overrides(doc: dict[str, Any], pairs: dict[str, Any]) -> dict[str, Any]:
    """Set ``section.key = value`` pairs (from ``--set``) inside ``doc['simulate']``."""
    if not pairs:
        return doc
    sim = doc.setdefault("simulate", {})
    for dotted, value in pairs.items():
        parts = dotted.split(".")
        if parts[0] == "simulate":
            parts = parts[1:]
        if len(parts) == 1 and parts[0] in ("seed", "realism"):
            sim[parts[0]] = value
            continue
        if len(parts) != 2 or parts[0] not in SECTIONS:
            hint = nearest(parts[0], SECTIONS) if parts else None
            tip = f" Did you mean '{hint}.{parts[-1]}'?" if hint and len(parts) == 2 else ""
            raise ConfigError(f"--set expects SECTION.KEY=VALUE with SECTION one of {', '.join(SECTIONS)}.{tip}",
                              key=dotted)
        table = sim.setdefault(parts[0], {})
        if not isinstance(table, dict):
            raise ConfigError("expected a table.", key=f"simulate.{parts[0]}")
        table[parts[1]] = value
    return doc


__all__ = ["ARCMIN", "ENCODER_SIDES", "G0", "MATCHED", "REALISM_PRESETS", "SECTIONS", "TABLE2_ENCODER_RAD",
           "TABLE2_IMU_M_S2", "ClockConfig", "EncoderConfig", "HeldOutConfig", "ImuConfig", "JointConfig",
           "OpticalConfig", "PathConfig", "RunGroup", "RunSpec", "ServoConfig", "SimulateSpec", "TrackerConfig",
           "TruthConfig", "apply_overrides", "check_path", "load_simulate_spec", "parse_simulate", "run_name",
           "single_path_spec"]
