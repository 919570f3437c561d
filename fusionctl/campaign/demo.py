"""``fusionctl demo``: the shipped demo pipeline run end to end into a folder of its own."""

from __future__ import annotations

import json
from pathlib import Path

import fusionctl.campaign.cache as cache
from fusionctl.campaign.pipeline import pipelines_dir
from fusionctl.campaign.root import MARKER
from fusionctl.campaign.runner import run_campaign
from fusionctl.campaign.summary import Summary
from fusionctl.errors import OutputExistsError
from fusionctl.progress import Progress

DEMO = "demo"


def demo_pipeline() -> Path:
    """The embedded demo pipeline (``pipelines/demo.toml`` shipped in the package)."""
    return pipelines_dir() / f"{DEMO}.toml"


def run_demo(out: str | Path, *, jobs: int | None = None, progress: Progress | None = None) -> Summary:
    """Simulate and process the demo campaign in ``out``; refuses a folder that is not a demo's.

    A folder holding an earlier demo is reused: only what changed is recomputed. ``progress``
    gets the campaign's events (``run_campaign``).
    """
    out = Path(out).resolve()
    if out.exists() and not out.is_dir():
        raise OutputExistsError("is a file, expected a folder for the demo campaign", file=out)
    if out.is_dir() and any(out.iterdir()):
        marker = cache.state_dir(out) / MARKER
        owner = None
        try:
            owner = json.loads(marker.read_text()).get("pipeline")
        except (OSError, ValueError, AttributeError):
            pass
        if owner != DEMO:
            raise OutputExistsError("exists and is not a fusionctl demo folder; choose another --out "
                                    "(nothing was written)", file=out)
    return run_campaign(demo_pipeline(), out, jobs=jobs, progress=progress)
