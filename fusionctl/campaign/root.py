"""The campaign root: what it holds, who owns it, and the lock that lets one campaign work on it.

A root belongs to one pipeline (``<root>/.fusionctl/campaign.json``, the marker); one
campaign at a time may work on it (``<root>/.fusionctl/lock``). No output of the campaign
may coincide with, or hold, a run folder.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import fusionctl.campaign.cache as cache
from fusionctl import __version__
from fusionctl.campaign.discover import RunPlan
from fusionctl.campaign.pipeline import Pipeline
from fusionctl.errors import (ConfigError, FusionError, OutputExistsError, UnsafeOutputError)
from fusionctl.io.atomic import folder_lock, write_text
from fusionctl.io.outputs import check_output

SUMMARY = "campaign-summary.json"
MARKER = "campaign.json"
CALIBRATION_FILE = "calibration.toml"
REGISTRATION_FILE = "registration.json"
SWEEP = "sweep.json"


class CampaignBusyError(FusionError):
    """Another campaign process holds the root's lock."""


def read_marker(root: Path) -> dict[str, Any]:
    """``<root>/.fusionctl/campaign.json`` ({} when absent or unreadable)."""
    try:
        doc = json.loads((cache.state_dir(root) / MARKER).read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def check_root(pipe: Pipeline, root: Path, runs: list[RunPlan] | None) -> dict[str, Any]:
    """A root is new, empty, already this pipeline's, or holds only this campaign's runs (and its file).

    Returns the root's marker (``.fusionctl/campaign.json``), empty for a new root.
    """
    if root.exists() and not root.is_dir():
        raise ConfigError("--root is a file, expected a folder", file=root)
    marker = cache.state_dir(root) / MARKER
    if marker.is_file():
        try:
            doc = json.loads(marker.read_text())
            owner = doc.get("pipeline")
        except (OSError, ValueError, AttributeError):
            doc, owner = {}, None
        if owner is not None and owner != pipe.name:
            raise OutputExistsError(f"this root holds the campaign of pipeline '{owner}', not '{pipe.name}'; "
                                    "choose another --root", file=root)
        return doc if isinstance(doc, dict) else {}
    if not root.is_dir():
        return {}
    own = {r.dir for r in runs or []} | {pipe.file}
    foreign = [p for p in root.iterdir() if p.name != cache.STATE_DIR and p.resolve() not in own]
    if foreign:
        raise OutputExistsError(f"folder is not empty and not a fusionctl campaign root (e.g. '{foreign[0].name}'); "
                                "choose a new --root so nothing of yours is overwritten", file=root)
    return {}


# What the campaign writes at its root, and in every run folder: no run folder may be one of these.
CAMPAIGN_OUTPUTS = ("report", SUMMARY, "campaign.json", "pipeline.toml", CALIBRATION_FILE, REGISTRATION_FILE,
                    cache.STATE_DIR)
RUN_OUTPUTS = ("streams", "aligned", "timing.json", "estimates", "evaluation", "report", cache.STATE_DIR)


def check_outputs(root: Path, runs: list[RunPlan]) -> None:
    """No output of the campaign may coincide with (or hold) a run folder, nor leave its folder
    through a symbolic link; UnsafeOutputError (exit 2) naming the folder, before anything is written."""
    dirs = [r.dir for r in runs]
    real = {d: d.resolve() for d in dirs}
    real_root = root.resolve()
    for r in runs:
        if real[r.dir] == real_root:
            raise UnsafeOutputError(f"run '{r.name}' is the campaign root itself; the campaign writes its "
                                    "report and state there: put the run in a folder of its own", file=r.dir)
    for name in CAMPAIGN_OUTPUTS:
        check_output(root / name, root, inputs=dirs, what=f"campaign's {name}")
    for r in runs:
        # An output of run r lies inside r's folder: only a run folder inside it can be hit
        # (the same test check_output makes, without resolving every other run per output).
        inside = [d for d in dirs if d != r.dir and real[d].is_relative_to(real[r.dir])]
        for name in RUN_OUTPUTS:
            check_output(r.dir / name, r.dir, inputs=inside, what=f"run's {name}")


@contextlib.contextmanager
def lock_root(root: Path) -> Iterator[None]:
    """Hold ``<root>/.fusionctl/lock``; the kernel releases it if the process is killed."""
    with folder_lock(root, "lock", busy=lambda: CampaignBusyError(
            "another fusionctl campaign is running on this root; wait for it to finish", file=root)):
        yield


def clean_state_temporaries(root: Path) -> None:
    """Leftovers of interrupted simulations in ``<root>/.fusionctl``."""
    for p in cache.state_dir(root).glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    for p in root.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def write_campaign_json(pipe: Pipeline, root: Path, runs: list[RunPlan]) -> None:
    """``<root>/campaign.json`` (the scored runs, the campaign report's list, and the reference
    runs) and ``<root>/pipeline.toml`` (a copy of the pipeline file)."""
    def entry(r: RunPlan) -> dict[str, Any]:
        rel = r.dir.relative_to(root).as_posix() if r.dir.is_relative_to(root) else str(r.dir)
        doc = {"name": r.name, "dir": rel, "path": r.path, "feed_mm_s": r.feed_mm_s, "repetition": r.repetition}
        if r.source is not None:
            doc["source"] = str(r.source.dir)
        return doc

    doc = {"name": pipe.name, "description": pipe.description, "pipeline": str(pipe.file),
           "fusionctl_version": __version__,
           "runs": [entry(r) for r in runs if not r.reference],
           "reference_runs": [entry(r) for r in runs if r.reference]}
    _write_if_changed(root / "campaign.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    with contextlib.suppress(OSError):   # the pipeline as run, for the record
        _write_if_changed(root / "pipeline.toml", pipe.file.read_text(encoding="utf-8"))


def _write_if_changed(path: Path, text: str) -> None:
    try:
        if path.read_text(encoding="utf-8") == text:
            return
    except OSError:
        pass
    write_text(path, text)


def prune_estimates(pipe: Pipeline, runs: list[RunPlan]) -> None:
    """Remove estimates the campaign made for labels no longer in the pipeline (so nobody scores them)."""
    labels = {e.label for e in pipe.estimators}
    for r in runs:
        d = cache.state_dir(r.dir)
        if not d.is_dir():
            continue
        for m in d.glob("estimate-*.json"):
            label = m.stem[len("estimate-"):]
            if label not in labels or r.reference:
                (r.dir / "estimates" / f"{label}.parquet").unlink(missing_ok=True)
                m.unlink(missing_ok=True)


__all__ = ["CALIBRATION_FILE", "CAMPAIGN_OUTPUTS", "MARKER", "REGISTRATION_FILE", "RUN_OUTPUTS", "SUMMARY", "SWEEP",
           "CampaignBusyError", "check_outputs", "check_root", "clean_state_temporaries", "lock_root",
           "prune_estimates", "read_marker", "write_campaign_json"]
