"""Finding a campaign's runs: the folders its ``[runs]`` table names, or those ``[simulate]`` makes.

Each run becomes a :class:`RunPlan` (its folder, path, feed and role). A run folder outside
the campaign root is planned as a copy under the root (``RunPlan.source``), made by
``fusionctl.campaign.runner.copy_in``.
"""

from __future__ import annotations

import contextlib
import glob as _glob
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fusionctl.campaign.copyin as copyin
from fusionctl.campaign.pipeline import Pipeline
from fusionctl.config import key_line
from fusionctl.errors import ConfigError, FusionError
from fusionctl.rundir import read_run_toml


@dataclass
class RunPlan:
    """One run of the campaign as planned: its folder, path and feed, its role."""

    name: str
    dir: Path
    path: str | None = None       # run.toml `path` (None when run.toml cannot be read)
    feed_mm_s: float | None = None
    repetition: int | None = None
    reference: bool = False       # a calibration run: fitted on, not scored
    simulated: bool = False       # made by this campaign's [simulate] (run.toml exists only after)
    info: Any = None              # RunInfo once run.toml was read
    error: str | None = None      # run.toml unreadable
    source: Any = None            # copyin.Source: a run folder outside the root, processed as a copy in ``dir``
    copied: list[str] = field(default_factory=list)   # its input files copied by this invocation

    def load(self) -> Any:
        """run.toml's RunInfo (read once); raises the ConfigError when it cannot be read."""
        if self.info is None and self.error is None:
            try:
                self.info = read_run_toml(self.dir)
            except FusionError as exc:
                self.error = str(exc)
        if self.error is not None:
            raise ConfigError(self.error)
        return self.info

    def load_quietly(self) -> None:
        with contextlib.suppress(FusionError):
            self.load()


def discover_runs(pipe: Pipeline, root: Path | None = None) -> list[RunPlan]:
    """The run directories a ``[runs]`` table names (folders, then glob matches), checked.

    With ``root``, a run folder outside it is planned as a copy ``<root>/<name>`` of it
    (``RunPlan.source``; ``copy_in`` makes the copy); else every run is processed in place.
    """
    base = pipe.file.parent
    found: list[tuple[Path, copyin.Source]] = []   # each folder, with how the pipeline named it
    assert pipe.runs is not None
    text = _pipeline_text(pipe)
    folders_line, glob_line = key_line(text, "runs", "folders"), key_line(text, "runs", "glob")
    for i, folder in enumerate(pipe.runs.folders):
        p = (base / folder).resolve()
        if not (p / "run.toml").is_file():
            raise ConfigError(f"'{folder}' is not a run directory (no run.toml in {p})", file=pipe.file,
                              key=f"runs.folders[{i}]", line=folders_line)
        found.append((p, copyin.Source(p, f"runs.folders[{i}]", folder, folders_line)))
    if pipe.runs.glob:
        pattern = pipe.runs.glob if os.path.isabs(pipe.runs.glob) else str(base / pipe.runs.glob)
        matches = [Path(m).resolve() for m in sorted(_glob.glob(pattern))]
        matches = [m for m in matches if (m / "run.toml").is_file()]
        if not matches:
            raise ConfigError(f"glob '{pipe.runs.glob}' matches no run directory (folders with a run.toml) "
                              f"under {base}", file=pipe.file, key="runs.glob", line=glob_line)
        known = {f for f, _ in found}
        found.extend((m, copyin.Source(m, "runs.glob", str(m), glob_line)) for m in matches if m not in known)
    plans = _run_plans(pipe, [f for f, _ in found])
    if root is None:
        return plans
    root = root.resolve()
    for plan, (folder, src) in zip(plans, found):
        if folder.is_relative_to(root):
            continue
        copy = root / folder.name
        copyin.check_copy(src, copy, plan.info, file=pipe.file)
        plan.source, plan.dir = src, copy
        plan.info = None               # read again from the copy once it is made
    return plans


def _pipeline_text(pipe: Pipeline) -> str:
    try:
        return pipe.file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return ""


def simulated_runs(pipe: Pipeline, root: Path, known: list | None = None) -> list[RunPlan]:
    """The runs the ``[simulate]`` table makes, as they will lie under ``root``.

    ``known`` is the list the root's marker kept from the last run of this same pipeline
    file ([name, path, feed, repetition] each), which spares importing the simulator.
    """
    if known is None:
        # Imports the simulator (numpy, pinocchio): only when the marker does not know the runs.
        from fusionctl.sim.spec import parse_simulate

        spec = parse_simulate(pipe.raw, file=pipe.file)
        known = [[r.name, r.path, r.feed_mm_s, r.repetition] for r in spec.run_specs()]
    return [RunPlan(name=n, dir=root / n, path=p, feed_mm_s=f, repetition=k, simulated=True)
            for n, p, f, k in known]


def _run_plans(pipe: Pipeline, dirs: list[Path]) -> list[RunPlan]:
    seen: dict[str, Path] = {}
    for d in dirs:
        if d.name in seen:
            raise ConfigError(f"two runs are named '{d.name}' ({seen[d.name]} and {d}); run names must be "
                              "unique in a campaign", file=pipe.file, key="runs")
        seen[d.name] = d
    return [_read_plan(d) for d in dirs]


def _read_plan(d: Path) -> RunPlan:
    plan = RunPlan(name=d.name, dir=d)
    plan.load_quietly()
    if plan.info is not None:
        plan.path, plan.feed_mm_s, plan.repetition = plan.info.path, plan.info.feed_mm_s, plan.info.repetition
    return plan


__all__ = ["RunPlan", "discover_runs", "simulated_runs"]
