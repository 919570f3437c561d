"""Simulated runs made once per test session and shared: the ``simulated`` fixture (conftest.py).

``simulated.copy(dest, "triangle", 150.0, seed=3)`` simulates (and, with ``ingest=True``,
ingests) a single-path run the first time any test asks for it, then hands out copies, so a
test may change its copy freely. ``simulated.original(...)`` is the shared run itself: read it,
never write to it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from fusionctl.sim import simulate_campaign, single_path_spec
from fusionctl.stages.ingest import ingest_run


class SimulatedRuns:
    """Single-path simulated runs by (path, feed, seed, overrides, ingest), made on first use."""

    def __init__(self, root: Path) -> None:
        self._root = root
        self._runs: dict[str, Path] = {}

    def original(self, path: str, feed_mm_s: float, *, seed: int, overrides: dict[str, Any] | None = None,
                 ingest: bool = False) -> Path:
        key = json.dumps([path, feed_mm_s, seed, overrides or {}, ingest], sort_keys=True)
        if key not in self._runs:
            spec = single_path_spec(path, feed_mm_s, seed=seed, overrides=overrides or {})
            run = simulate_campaign(spec, self._root / f"run{len(self._runs):03d}")[0]
            if ingest:
                ingest_run(run)
            self._runs[key] = run
        return self._runs[key]

    def copy(self, dest: Path, path: str, feed_mm_s: float, **kwargs: Any) -> Path:
        """A private copy of the run under ``dest`` (its folder name kept)."""
        source = self.original(path, feed_mm_s, **kwargs)
        target = Path(dest) / source.name
        shutil.copytree(source, target)
        return target
