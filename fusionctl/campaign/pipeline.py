"""Pipeline files (``pipelines/*.toml``): what a campaign runs, loaded and validated.

A pipeline names where the runs are (``[runs]`` folders/glob, or ``[simulate]`` to
generate them under the campaign root), the robot model and calibration, the
estimator matrix (``[[estimators]]``, each with its own label), the registration
mode and the report options. Relative paths are relative to the pipeline file's
folder. Every error names the file, the key (and the line where it can be found),
and for an unknown key the nearest valid one. See docs/campaign.md for the format.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from fusionctl import __version__
from fusionctl.campaign.plugins import plugin_config_class, plugin_identity, plugin_names
from fusionctl.campaign.stages import calibrate_option_names
from fusionctl.config import build_config, load_toml
from fusionctl.config import key_line as _line_of
from fusionctl.errors import ConfigError, nearest

NONE = "none"   # an estimator's calibration: the robot's nominal model, no calibration file
FIT = "fit"     # the calibration fitted by the campaign (`fusionctl calibrate` on its calibration run)

REGISTRATION_MODES = ("calibration-run", "leave-one-out", "self")


@dataclass(frozen=True)
class RunsSpec:
    """Existing run directories: explicit folders and/or a glob (relative to the pipeline file)."""

    folders: list[str] = field(default_factory=list, metadata={"doc": "run directories"})
    glob: str = field(default="", metadata={"doc": "glob pattern matching run directories"})


@dataclass(frozen=True)
class IngestSpec:
    """Options of the ingest stage (`fusionctl ingest`)."""

    rates: list[float] = field(default_factory=list,
                               metadata={"unit": "Hz", "doc": "resampled views written to aligned/ at ingest "
                                                              "(default none: made on request)"})
    formats: dict = field(default_factory=dict,
                          metadata={"doc": "device = format overrides of the auto-detection"})


@dataclass(frozen=True)
class CalibrateSpec:
    """Options of the calibration fit used when ``calibration = "fit"``."""

    runs: list[str] = field(default_factory=list,
                            metadata={"doc": "names (or globs) of the runs to fit on; "
                                             "default: every run whose run.toml path is 'calibration'"})
    options: dict = field(default_factory=dict, metadata={"doc": "passed to the calibrate stage"})


@dataclass(frozen=True)
class RegistrationSpec:
    """How ``T_tracker_base`` is fitted for scoring (docs/evaluation.md)."""

    mode: Literal["calibration-run", "leave-one-out", "self"] = field(
        default="calibration-run", metadata={"doc": "data the registration is fitted on"})
    source: Literal["rpd", "fk"] = field(default="rpd", metadata={"doc": "reference TCP source of the fit"})


@dataclass(frozen=True)
class ReportSpec:
    """Which reports the campaign renders."""

    runs: bool = field(default=True, metadata={"doc": "render <run>/report/index.html for every run"})
    campaign: bool = field(default=True, metadata={"doc": "render <root>/report/index.html"})
    recordings: bool = field(default=False, metadata={
        "doc": "write each run report's rerun recording (else `fusionctl view RUN` makes it on first use)"})
    self_contained: bool = field(default=False, metadata={
        "doc": "embed the figures in each page instead of figures/*.png beside it"})


@dataclass(frozen=True)
class SweepParameter:
    """One swept simulation parameter: a ``[simulate]`` key (``section.key``) and its values."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class SweepSpec:
    """``[sweep]``: a matrix over simulation parameters, each point a campaign of its own.

    ``matrix = "one-at-a-time"`` varies each parameter alone (the others at the pipeline's
    values); ``"grid"`` runs every combination. ``repetitions`` replaces every
    ``[[simulate.runs]]`` entry's repetitions but the calibration run's (None: as listed)."""

    parameters: tuple[SweepParameter, ...]
    matrix: str = "one-at-a-time"
    repetitions: int | None = None


@dataclass(frozen=True)
class SweepPoint:
    """One point of a sweep: its name (a folder under ``<root>/points``) and the values set."""

    name: str
    values: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class EstimatorEntry:
    """One column of the estimator matrix: a plugin with a config, under its own label."""

    name: str
    label: str
    config: dict[str, Any]
    calibration: str | None      # None: the pipeline's; "none": nominal model; "fit"; or an absolute path
    robot: str | None            # None: the pipeline's robot (or run.toml's when that is unset)
    index: int                   # 1-based position among the [[estimators]] tables
    timeout_s: float | None = None   # None: fusionctl.stages.estimate.DEFAULT_TIMEOUT_S


@dataclass(frozen=True)
class Pipeline:
    """A parsed, validated pipeline file."""

    file: Path
    name: str
    description: str
    robot: str | None
    tool: str | None
    calibration: str | None      # None (run.toml's), "none", "fit" or an absolute path
    runs: RunsSpec | None
    simulate: dict[str, Any] | None
    ingest: IngestSpec
    calibrate: CalibrateSpec
    estimators: tuple[EstimatorEntry, ...]
    registration: RegistrationSpec
    report: ReportSpec
    raw: dict[str, Any] = field(repr=False, default_factory=dict)
    sweep: SweepSpec | None = None

    def estimator(self, label: str) -> EstimatorEntry:
        for e in self.estimators:
            if e.label == label:
                return e
        raise KeyError(label)

    def uses_fit(self) -> bool:
        """True when some estimator uses the calibration fitted by the campaign."""
        return any(self.estimator_calibration(e) == FIT for e in self.estimators)

    def estimator_calibration(self, entry: EstimatorEntry) -> str | None:
        """The calibration ``entry`` runs with: None (run.toml's), "none" (nominal), "fit" or a path."""
        return entry.calibration if entry.calibration is not None else self.calibration


TOP_KEYS = ("name", "description", "robot", "tool", "calibration", "runs", "simulate", "ingest",
            "calibrate", "estimators", "registration", "report", "sweep")
SWEEP_KEYS = ("parameters", "matrix", "repetitions")
SWEEP_PARAMETER_KEYS = ("key", "values")
SWEEP_MATRICES = ("one-at-a-time", "grid")
FEED_KEY = "feed_mm_s"   # a swept key that sets the feed of every run but the calibration run
ESTIMATOR_KEYS = ("name", "label", "config", "calibration", "robot", "timeout_s")
_LABEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def pipelines_dir() -> Path:
    """The folder of the pipelines shipped with fusionctl (``pipelines/`` via the package link)."""
    return Path(str(resources.files("fusionctl") / "pipelines"))


def builtin_pipelines() -> list[str]:
    """Names of the shipped pipelines (``walderich2024``, ``demo``, ...)."""
    d = pipelines_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def resolve_pipeline(name_or_path: str | Path) -> Path:
    """A pipeline file path, or the shipped pipeline of that name when no such file exists."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.exists():
        raise ConfigError("is a folder, expected a pipeline TOML file", file=p)
    if p.suffix == "" and p.name in builtin_pipelines() and len(p.parts) == 1:
        return pipelines_dir() / f"{p.name}.toml"
    hint = nearest(p.stem, builtin_pipelines())
    tip = f" Did you mean the shipped pipeline '{hint}'?" if hint else ""
    raise ConfigError(f"pipeline file not found; shipped pipelines: {', '.join(builtin_pipelines())}.{tip}",
                      file=p)


def load_pipeline(name_or_path: str | Path, *, check_estimators: bool = True,
                  check_simulate: bool = True) -> Pipeline:
    """Read and validate a pipeline file (or a shipped pipeline by name).

    With ``check_estimators`` every estimator name is looked up among the installed
    plugins and its config checked against the plugin's typed config (a plugin that is
    installed but cannot be loaded is left for the campaign to report per run); with
    ``check_simulate`` the ``[simulate]`` table goes through the simulator's parser. Both
    import heavy modules; the campaign skips them when nothing changed since the last check.
    """
    file = resolve_pipeline(name_or_path).resolve()
    doc = load_toml(file)
    text = file.read_text(encoding="utf-8")
    pipe = parse_pipeline(doc, file, text=text, check_simulate=check_simulate)
    if check_estimators:
        _check_estimators(pipe, text)
    return pipe


def _text(pipe: Pipeline) -> str:
    try:
        return pipe.file.read_text(encoding="utf-8")
    except OSError:
        return ""


def check_estimators(pipe: Pipeline) -> None:
    """Estimator names and configs of ``pipe`` against the installed plugins (imports them)."""
    _check_estimators(pipe, _text(pipe))


def check_calibrate_options(pipe: Pipeline) -> None:
    """``[calibrate] options`` against the keyword options of the calibrate stage."""
    if not pipe.calibrate.options:
        return
    valid = calibrate_option_names()
    for key in pipe.calibrate.options:
        if key not in valid:
            hint = nearest(key, valid)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown calibrate option; valid: {', '.join(valid)}.{tip}", file=pipe.file,
                              key=f"calibrate.options.{key}", line=_line_of(_text(pipe), "calibrate", key))


def check_simulate(pipe: Pipeline) -> None:
    """The ``[simulate]`` table of ``pipe`` through the simulator's parser (imports the simulator)."""
    if pipe.simulate is not None:
        _check_simulate(pipe.raw, pipe.file, _text(pipe))
    if pipe.sweep is not None:
        _parse_sweep(pipe.raw, pipe.file, _text(pipe), check_simulate=True)


def validation_key(pipe: Pipeline) -> str:
    """Changes when the pipeline file or an installed estimator it uses changes (to skip re-checks)."""
    plugins = [plugin_identity(n) for n in sorted({e.name for e in pipe.estimators})]
    return hashlib.sha256(json.dumps([_text(pipe), plugins, __version__], sort_keys=True).encode()).hexdigest()


def parse_pipeline(doc: dict[str, Any], file: Path, *, text: str = "", check_simulate: bool = True) -> Pipeline:
    """Validate the TOML document ``doc`` of pipeline ``file`` (structure only, no plugin lookup)."""
    file = Path(file)
    base = file.parent

    def err(msg: str, key: str, section: str = "", nth: int = 0) -> ConfigError:
        return ConfigError(msg, file=file, key=key, line=_line_of(text, section, key.rsplit(".", 1)[-1], nth))

    _unknown_keys(doc, TOP_KEYS, file, text, "", "pipeline")
    name = doc.get("name")
    if not isinstance(name, str) or not _LABEL_RE.match(name):
        raise err("required: a name of letters, digits, '.', '_' or '-'", "name")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise err("expected a string", "description")
    robot = _opt_str(doc, "robot", lambda m, k: err(m, k))
    tool = _opt_str(doc, "tool", lambda m, k: err(m, k))
    if robot is not None:
        _check_robot(robot, base, lambda m: err(m, "robot"))
    cal = _calibration_value(doc.get("calibration"), base, lambda m: err(m, "calibration"))

    runs = None
    if "runs" in doc:
        runs = _table(doc, "runs", RunsSpec, file, text)
        if not runs.folders and not runs.glob:
            raise err("give 'folders' or 'glob' (or remove [runs] and use [simulate])", "runs", "runs")
    simulate = doc.get("simulate")
    if simulate is not None and not isinstance(simulate, dict):
        raise err("expected a table", "simulate")
    if runs is None and simulate is None:
        raise ConfigError("the pipeline says nowhere where its runs are: add [runs] folders/glob "
                          "or a [simulate] table", file=file, key="runs")
    if runs is not None and simulate is not None:
        raise ConfigError("give either [runs] (existing recordings) or [simulate], not both",
                          file=file, key="simulate", line=_line_of(text, "simulate", None))
    if simulate is not None and check_simulate:
        _check_simulate(doc, file, text)

    ingest = _table(doc, "ingest", IngestSpec, file, text)
    if any(r <= 0 for r in ingest.rates):     # an empty list: no view written (made on request)
        raise err("expected a list of positive rates in Hz", "ingest.rates", "ingest")
    for dev, fmt in ingest.formats.items():
        if not isinstance(fmt, str):
            raise err(f"expected a format name, got {fmt!r}", f"ingest.formats.{dev}", "ingest")
    calibrate = _table(doc, "calibrate", CalibrateSpec, file, text)
    registration = _table(doc, "registration", RegistrationSpec, file, text)
    report = _table(doc, "report", ReportSpec, file, text)

    est_doc = doc.get("estimators")
    if not isinstance(est_doc, list) or not est_doc or not all(isinstance(e, dict) for e in est_doc):
        raise ConfigError("at least one [[estimators]] table is required (e.g. name = \"rpd\")",
                          file=file, key="estimators")
    entries = []
    labels: dict[str, int] = {}
    for i, e in enumerate(est_doc, start=1):
        where = f"estimators[{i}]"
        _unknown_keys(e, ESTIMATOR_KEYS, file, text, "estimators", f"[[estimators]] #{i}", nth=i, prefix=where)
        ename = e.get("name")
        if not isinstance(ename, str) or not ename:
            raise err("required: the estimator plugin's name (see `fusionctl plugins`)", f"{where}.name",
                      "estimators", i)
        label = e.get("label", ename)
        if not isinstance(label, str) or not _LABEL_RE.match(label):
            raise err(f"a label is a file name of letters, digits, '.', '_' or '-', got {label!r}",
                      f"{where}.label", "estimators", i)
        if label in labels:
            raise err(f"label '{label}' is already used by [[estimators]] #{labels[label]}; "
                      "give each configuration its own label", f"{where}.label", "estimators", i)
        labels[label] = i
        config = e.get("config", {})
        if not isinstance(config, dict):
            raise err("expected a table of the estimator's config values", f"{where}.config", "estimators", i)
        ecal = e.get("calibration")
        ecal = None if ecal is None else _calibration_value(
            ecal, base, lambda m: err(m, f"{where}.calibration", "estimators", i))
        erobot = _opt_str(e, "robot", lambda m, k: err(m, f"{where}.{k}", "estimators", i))
        if erobot is not None:
            _check_robot(erobot, base, lambda m: err(m, f"{where}.robot", "estimators", i))
        timeout = e.get("timeout_s")
        if timeout is not None and (isinstance(timeout, bool) or not isinstance(timeout, (int, float))
                                    or not 0 < timeout < float("inf")):
            raise err(f"a timeout is a positive number of seconds, got {timeout!r}", f"{where}.timeout_s",
                      "estimators", i)
        entries.append(EstimatorEntry(name=ename, label=label, config=dict(config), calibration=ecal,
                                      robot=erobot, index=i,
                                      timeout_s=None if timeout is None else float(timeout)))

    sweep = None
    if "sweep" in doc:
        sweep = _parse_sweep(doc, file, text, check_simulate=check_simulate)
    pipe = Pipeline(file=file, name=name, description=description, robot=robot, tool=tool,
                    calibration=cal, runs=runs, simulate=simulate, ingest=ingest, calibrate=calibrate,
                    estimators=tuple(entries), registration=registration, report=report, raw=doc, sweep=sweep)
    return pipe


# ---------------------------------------------------------------- sweeps


def _parse_sweep(doc: dict, file: Path, text: str, *, check_simulate: bool) -> SweepSpec:
    """``[sweep]`` validated: a table of [[sweep.parameters]] (key, values), matrix, repetitions;
    each key and value checked through the simulator's parser (nearest-key hint on a typo)."""
    table = doc["sweep"]

    def err(msg: str, key: str, nth: int = 0) -> ConfigError:
        section = "sweep.parameters" if key.startswith("sweep.parameters") else "sweep"
        return ConfigError(msg, file=file, key=key, line=_line_of(text, section, key.rsplit(".", 1)[-1], nth))

    if not isinstance(table, dict):
        raise err("expected a table", "sweep")
    if doc.get("simulate") is None:
        raise err("a sweep varies simulation parameters: it needs a [simulate] table", "sweep")
    _unknown_keys(table, SWEEP_KEYS, file, text, "sweep", "[sweep]", prefix="sweep")
    matrix = table.get("matrix", "one-at-a-time")
    if matrix not in SWEEP_MATRICES:
        hint = nearest(str(matrix), SWEEP_MATRICES)
        tip = f" Did you mean '{hint}'?" if hint else ""
        raise err(f"unknown matrix {matrix!r}; valid choices: {', '.join(SWEEP_MATRICES)}.{tip}", "sweep.matrix")
    reps = table.get("repetitions")
    if reps is not None and (isinstance(reps, bool) or not isinstance(reps, int) or reps < 1):
        raise err(f"expected a positive integer, got {reps!r}", "sweep.repetitions")
    params_doc = table.get("parameters")
    if not isinstance(params_doc, list) or not params_doc or not all(isinstance(p, dict) for p in params_doc):
        raise err("expected one or more [[sweep.parameters]] tables with key and values", "sweep.parameters")
    params = []
    for i, p in enumerate(params_doc, start=1):
        where = f"sweep.parameters[{i}]"
        _unknown_keys(p, SWEEP_PARAMETER_KEYS, file, text, "sweep.parameters", f"[[sweep.parameters]] #{i}",
                      nth=i, prefix=where)
        key, values = p.get("key"), p.get("values")
        if not isinstance(key, str) or not key:
            raise err("required: a simulation key as SECTION.KEY, e.g. \"optical.noise_m_s\"", f"{where}.key", i)
        key = key.removeprefix("simulate.")
        if not isinstance(values, list) or not values:
            raise err("expected a non-empty list of values", f"{where}.values", i)
        if key in (q.key for q in params):
            raise err(f"'{key}' is swept twice; list its values once", f"{where}.key", i)
        if key == FEED_KEY:
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in values):
                raise err("feeds are positive numbers in mm/s", f"{where}.values", i)
        elif check_simulate:
            # the simulator's package imports pinocchio: only when a [simulate] table is parsed
            from fusionctl.sim.spec import apply_overrides, parse_simulate

            for v in values:
                try:
                    parse_simulate(apply_overrides(_with_simulate_copy(doc), {key: v}), file=file)
                except ConfigError as exc:
                    raise ConfigError(f"{where} ({key} = {v!r}): {exc.message}", file=file,
                                      key=f"{where}.key" if "--set" in exc.message or "unknown" in exc.message
                                      else f"{where}.values",
                                      line=_line_of(text, "sweep.parameters", "key", i)) from None
        params.append(SweepParameter(key, tuple(values)))
    return SweepSpec(parameters=tuple(params), matrix=matrix, repetitions=reps)


def _with_simulate_copy(doc: dict) -> dict:
    import copy

    out = dict(doc)
    out["simulate"] = copy.deepcopy(doc.get("simulate") or {})
    out.pop("sweep", None)
    return out


def _value_text(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def sweep_points(sweep: SweepSpec) -> list[SweepPoint]:
    """The campaigns of a sweep in order, each named by what it sets ("optical.noise_m_s=0.01")."""
    import itertools

    if sweep.matrix == "grid":
        combos = itertools.product(*[[(p.key, v) for v in p.values] for p in sweep.parameters])
        sets = [tuple(c) for c in combos]
    else:
        sets = [((p.key, v),) for p in sweep.parameters for v in p.values]
    return [SweepPoint(",".join(f"{k}={_value_text(v)}" for k, v in s), s) for s in sets]


def point_pipeline(pipe: Pipeline, point: SweepPoint) -> Pipeline:
    """The campaign of one sweep point: ``pipe`` with the point's simulation values set,
    the sweep's repetitions, and no sweep."""
    # the simulator's package imports pinocchio: only when a [simulate] table is parsed
    from fusionctl.sim.spec import apply_overrides

    values = dict(point.values)
    feed = values.pop(FEED_KEY, None)
    doc = apply_overrides(_with_simulate_copy(pipe.raw), values)
    reps = pipe.sweep.repetitions if pipe.sweep is not None else None
    runs = []
    for r in doc["simulate"].get("runs", []):
        if isinstance(r, dict) and r.get("path") != "calibration":
            r = dict(r, **({"repetitions": reps} if reps is not None else {}),
                     **({"feed_mm_s": float(feed)} if feed is not None else {}))
        runs.append(r)
    doc["simulate"]["runs"] = runs
    return dataclasses.replace(pipe, simulate=doc["simulate"], raw=doc, sweep=None)


# ---------------------------------------------------------------- helpers


def _unknown_keys(table: dict, allowed, file: Path, text: str, section: str, what: str,
                  nth: int = 0, prefix: str = "") -> None:
    for key in table:
        if key not in allowed:
            hint = nearest(key, allowed)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown key in {what}; valid keys: {', '.join(allowed)}.{tip}",
                              file=file, key=f"{prefix}.{key}" if prefix else key,
                              line=_line_of(text, section, key, nth))


def _table(doc: dict, section: str, cls: type, file: Path, text: str):
    value = doc.get(section, {})
    if not isinstance(value, dict):
        raise ConfigError("expected a table", file=file, key=section, line=_line_of(text, "", section))
    try:
        return build_config(cls, value, source=f"[{section}]")
    except ConfigError as exc:
        key = f"{section}.{exc.key}" if exc.key else section
        raise ConfigError(exc.message, file=file, key=key,
                          line=_line_of(text, section, exc.key) if exc.key else None) from None


def _opt_str(table: dict, key: str, err) -> str | None:
    value = table.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise err(f"expected a non-empty string, got {value!r}", key)
    return value


def robot_names() -> list[str]:
    """The built-in robot models (the TOML files of fusionctl/robots, read without importing numpy)."""
    return sorted(p.name[:-5] for p in (resources.files("fusionctl") / "robots").iterdir()
                  if p.name.endswith(".toml"))


def _check_robot(robot: str, base: Path, raise_: Any) -> None:
    if robot.endswith(".toml"):
        if not (base / robot).is_file():
            raise raise_(f"robot file '{robot}' not found")
        return
    if robot not in robot_names():
        hint = nearest(robot, robot_names())
        tip = f" Did you mean '{hint}'?" if hint else ""
        raise raise_(f"unknown robot '{robot}'; valid choices: {', '.join(robot_names())}.{tip}")


def _calibration_value(value: Any, base: Path, raise_) -> str | None:
    """``"fit"``, ``"none"``, a path (made absolute), or None for empty/absent (run.toml's)."""
    if value is None or value == "":
        return None
    choices = '"fit", "none"'
    if not isinstance(value, str):
        raise raise_(f"expected {choices} or a calibration file path, got {value!r}")
    if value in (FIT, NONE):
        return value
    path = (base / value).resolve()
    if not path.is_file():
        hint = nearest(value, [FIT, NONE])
        tip = f" Did you mean '{hint}'?" if hint else ""
        raise raise_(f"calibration file '{value}' not found (valid words: {choices}).{tip}")
    return str(path)


def _check_simulate(doc: dict, file: Path, text: str) -> None:
    """The ``[simulate]`` table through the simulator's own parser (fusionctl.sim.spec)."""
    # the simulator's package imports pinocchio: only when a [simulate] table is parsed
    from fusionctl.sim.spec import parse_simulate

    try:
        parse_simulate(doc, file=file)
    except ConfigError as exc:
        if exc.line is None and exc.key:
            parts = exc.key.rsplit(".", 1)
            section = parts[0] if len(parts) == 2 else ""
            section = re.sub(r"\[\d+\]$", "", section)
            m = re.search(r"\[(\d+)\]", exc.key)
            exc.line = _line_of(text, section, parts[-1], int(m.group(1)) + 1 if m else 0)
            exc.args = (str(exc),)
        raise


def _check_estimators(pipe: Pipeline, text: str) -> None:
    """Estimator names against the installed plugins; configs against their typed configs."""
    names = plugin_names()
    for e in pipe.estimators:
        where = f"estimators[{e.index}]"
        if e.name not in names:
            hint = nearest(e.name, names)
            tip = f" Did you mean '{hint}'?" if hint else ""
            raise ConfigError(f"unknown estimator '{e.name}'; installed: {', '.join(sorted(names))}.{tip}",
                              file=pipe.file, key=f"{where}.name",
                              line=_line_of(text, "estimators", "name", e.index))
        cls = plugin_config_class(e.name)
        if cls is None:  # installed but cannot be loaded: each run's stage reports why
            continue
        try:
            build_config(cls, e.config, source=f"the config of estimator '{e.name}'")
        except ConfigError as exc:
            key = f"{where}.config.{exc.key}" if exc.key else f"{where}.config"
            raise ConfigError(exc.message, file=pipe.file, key=key,
                              line=_line_of(text, "estimators", exc.key, e.index) if exc.key else None) from None


def pipeline_summary(pipe: Pipeline) -> dict[str, Any]:
    """A JSON-able description of the pipeline (for the campaign summary)."""
    return {
        "name": pipe.name, "file": str(pipe.file), "description": pipe.description,
        "robot": pipe.robot, "tool": pipe.tool, "calibration": pipe.calibration,
        "estimators": [dataclasses.asdict(e) for e in pipe.estimators],
        "registration": dataclasses.asdict(pipe.registration),
        "sweep": dataclasses.asdict(pipe.sweep) if pipe.sweep is not None else None,
    }
