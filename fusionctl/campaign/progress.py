"""A one-line progress display of a campaign on stderr (runs done, stages, ETA).

Shown only when stderr is a terminal; ``Progress.for_stderr()`` returns None otherwise,
so batch jobs and pipes see nothing but the final output.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from fusionctl.campaign.graph import FINISHED, Node, NodeState


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


class Progress:
    """Receives every stage state change of ``run_campaign`` and redraws one line (<= 10 per second)."""

    def __init__(self, stream: TextIO, *, min_interval_s: float = 0.1) -> None:
        self.stream = stream
        self.min_interval_s = min_interval_s
        self._last = 0.0
        self._t0 = time.perf_counter()
        self._phase = ""
        self._nodes: dict[str, Node] = {}
        self._states: dict[str, str] = {}
        self._drawn = False

    @classmethod
    def for_stderr(cls) -> Progress | None:
        err = sys.stderr
        return cls(err) if err.isatty() else None

    def start(self, phase: str, nodes: list[Node]) -> None:
        self._phase = phase
        for n in nodes:
            self._nodes[n.id] = n
            self._states.setdefault(n.id, "pending")
        self._draw(force=True)

    def update(self, phase: str, node: Node, state: NodeState) -> None:
        self._phase = phase
        self._nodes.setdefault(node.id, node)
        self._states[node.id] = state.status
        self._draw()

    def note(self, text: str) -> None:
        """A message on a line of its own, above the progress line."""
        self.stream.write("\r\x1b[K" + text + "\n")
        self.stream.flush()
        if self._drawn:
            self._draw(force=True)

    def tick(self) -> None:
        """Redraw while nothing changes (elapsed time and ETA move on)."""
        self._draw()

    def line(self) -> str:
        states = self._states
        total = len(states)
        done = sum(1 for s in states.values() if s in FINISHED)
        skipped = sum(1 for s in states.values() if s == "skipped")
        failed = sum(1 for s in states.values() if s in ("failed", "blocked"))
        running = sum(1 for s in states.values() if s == "running")
        computed = sum(1 for s in states.values() if s == "computed")
        runs: dict[str, bool] = {}
        for nid, n in self._nodes.items():
            if n.run is not None:
                runs[n.run] = runs.get(n.run, True) and states.get(nid) in FINISHED
        elapsed = time.perf_counter() - self._t0
        parts = [f"{self._phase}"]
        if runs:
            parts.append(f"runs {sum(runs.values())}/{len(runs)}")
        parts.append(f"stages {done}/{total}" + (f" ({skipped} up to date)" if skipped else ""))
        if failed:
            parts.append(f"{failed} failed")
        if running:
            parts.append(f"{running} running")
        if computed and done < total:
            eta = elapsed / max(1, done - skipped) * (total - done)
            parts.append(f"ETA {_fmt_s(eta)}")
        parts.append(_fmt_s(elapsed))
        return " | ".join(parts)

    def _draw(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last < self.min_interval_s:
            return
        self._last = now
        self.stream.write("\r" + self.line() + "\x1b[K")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self._drawn:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()
