"""Drawing progress on stderr: the one place that turns ``ProgressEvent``s into text.

Every drawer is a ``fusionctl.progress.Progress`` (a callable taking one ProgressEvent).

The campaign (``campaign_progress``): on a terminal, ``CampaignBar`` redraws one line: a
bar, runs and stages done, the stages running now (by name and run), a smoothed ETA and
the elapsed time. Piped or in a batch job, ``CampaignLog`` prints one log line per
finished stage (status, stage, run, seconds) instead.

The ETA is the remaining stages times the mean wall time per computed stage, smoothed
exponentially at each finished stage; it is left out until a few stages (3, or a tenth
of those to compute) have finished, and between changes it counts down.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import click

from fusionctl.progress import Progress, ProgressEvent

# The states of a campaign stage that are final (fusionctl.campaign.graph.FINISHED).
FINISHED = ("skipped", "computed", "failed", "blocked")


def _fmt_s(s: float) -> str:
    s = round(s)
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


def stage_line(status: str, stage: str, run: str | None, seconds: float) -> str:
    """One finished stage as a log line: status, stage, run ('campaign' for none), seconds."""
    return f"{status:<10} {stage:<22} {run or 'campaign':<24} {seconds:7.1f} s"


class Eta:
    """A smoothed estimate of the time left, None until it rests on enough finished stages."""

    def __init__(self, *, alpha: float = 0.3, min_stages: int = 3) -> None:
        self.alpha = alpha
        self.min_stages = min_stages
        self._value: float | None = None     # seconds left at time _at
        self._at = 0.0

    def observe(self, elapsed_s: float, counts: tuple[int, int, int]) -> None:
        """A stage finished ``elapsed_s`` seconds in; ``counts``: (finished, skipped, total) stages."""
        done, skipped, total = counts
        computed = done - skipped
        to_compute = total - skipped
        if computed < max(self.min_stages, to_compute // 10) or done >= total:
            return
        raw = elapsed_s / computed * (total - done)
        if self._value is None:
            self._value = raw
        else:
            self._value = self.alpha * raw + (1 - self.alpha) * self.remaining(elapsed_s)
        self._at = elapsed_s

    def remaining(self, elapsed_s: float) -> float | None:
        """Seconds left now (counting down since the last finished stage), or None while unstable."""
        if self._value is None:
            return None
        return max(0.0, self._value - (elapsed_s - self._at))


class CampaignBar:
    """The campaign's events redrawn as one line on ``stream`` (at most every ``min_interval_s``)."""

    def __init__(self, stream: TextIO, *, min_interval_s: float = 0.1) -> None:
        self.stream = stream
        self.min_interval_s = min_interval_s
        self._last = 0.0
        self._t0 = time.perf_counter()
        self._phase = ""
        self._stages: dict[tuple[str, str], str] = {}    # (run or "", stage) -> status
        self._drawn = False
        self._eta: Eta = Eta()

    def __call__(self, event: ProgressEvent) -> None:
        if event.kind == "state":
            self._state(event)
        elif event.kind == "start":
            self._phase = event.message
            self._draw(force=True)
        elif event.kind == "note":
            self.note(event.message)
        elif event.kind == "tick":
            self._draw()

    def _state(self, event: ProgressEvent) -> None:
        key = (event.item, event.stage)
        if event.status == "pending":
            self._stages.setdefault(key, "pending")
            return
        self._stages[key] = event.status
        if event.status in FINISHED:
            self._eta.observe(time.perf_counter() - self._t0, self._counts())
        self._draw()

    def _counts(self) -> tuple[int, int, int]:
        """(finished, skipped, total) stages."""
        states = self._stages.values()
        return (sum(1 for s in states if s in FINISHED), sum(1 for s in states if s == "skipped"),
                len(self._stages))

    def note(self, text: str) -> None:
        """A message on a line of its own, above the progress line."""
        self.stream.write("\r\x1b[K" + text + "\n")
        self.stream.flush()
        if self._drawn:
            self._draw(force=True)

    def line(self) -> str:
        states = self._stages
        total = len(states)
        done = sum(1 for s in states.values() if s in FINISHED)
        skipped = sum(1 for s in states.values() if s == "skipped")
        failed = sum(1 for s in states.values() if s in ("failed", "blocked"))
        running = sum(1 for s in states.values() if s == "running")
        computed = sum(1 for s in states.values() if s == "computed")
        runs: dict[str, bool] = {}
        for (run, _stage), status in states.items():
            if run:
                runs[run] = runs.get(run, True) and status in FINISHED
        elapsed = time.perf_counter() - self._t0
        parts = [f"{self._phase}"]
        if runs:
            parts.append(f"runs {sum(runs.values())}/{len(runs)}")
        parts.append(f"stages {done}/{total}" + (f" ({skipped} up to date)" if skipped else ""))
        if failed:
            parts.append(f"{failed} failed")
        if running:
            names = [f"{stage} {run or 'campaign'}" for (run, stage), s in states.items() if s == "running"]
            shown = ", ".join(names[:3]) + (f" +{len(names) - 3}" if len(names) > 3 else "")
            parts.append(f"{running} running: {shown}")
        eta = self._eta.remaining(elapsed) if computed and done < total else None
        if eta is not None:
            parts.append(f"ETA {_fmt_s(eta)}")
        parts.append(_fmt_s(elapsed))
        width = 20
        filled = int(width * done / total) if total else 0
        parts.insert(1, f"[{'#' * filled}{'.' * (width - filled)}]")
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
        """End the line (when one was drawn)."""
        if self._drawn:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()


class CampaignLog:
    """The campaign's events for a pipe or a log file: one line per finished stage, nothing redrawn.

        computed  ingest          triangle_f150_r01      3.2 s
    """

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self._started: dict[tuple[str, str], float] = {}
        self._printed: set[tuple[str, str]] = set()

    def __call__(self, event: ProgressEvent) -> None:
        if event.kind == "note":
            self.stream.write(event.message + "\n")
            self.stream.flush()
        elif event.kind == "state":
            self._state(event)

    def _state(self, event: ProgressEvent) -> None:
        now = time.perf_counter()
        key = (event.item, event.stage)
        if event.status == "running":
            self._started.setdefault(key, now)
            return
        if event.status not in FINISHED or key in self._printed:
            return
        self._printed.add(key)
        seconds = event.seconds or (now - self._started.get(key, now))
        status = "up-to-date" if event.status == "skipped" else event.status
        self.stream.write(stage_line(status, event.stage, event.item or None, seconds) + "\n")
        self.stream.flush()

    def close(self) -> None:
        pass


def campaign_progress(stream: TextIO | None = None) -> CampaignBar | CampaignLog:
    """The campaign drawer that fits ``stream`` (default stderr): a bar on a terminal, else log lines."""
    err = stream if stream is not None else sys.stderr
    return CampaignBar(err) if err.isatty() else CampaignLog(err)


def report_progress() -> Progress:
    """A campaign's run reports: redrawn "report k/n run" on a terminal, else one line each."""
    tty = sys.stderr.isatty()

    def show(event: ProgressEvent) -> None:
        k, n, name = event.done, event.total, event.item
        if tty:
            print(f"\rreport {k}/{n} {name}\033[K", end="" if k < n else "\n", file=sys.stderr, flush=True)
        else:
            click.echo(f"report {name} ({k}/{n})", err=True)

    return show


def simulate_progress() -> Progress:
    """One line per simulated run, piped or not: name, done/total, seconds since this call."""
    t0 = time.perf_counter()

    def show(event: ProgressEvent) -> None:
        click.echo(f"simulated {event.item} ({event.done}/{event.total}, {time.perf_counter() - t0:.1f} s)",
                   err=True)

    return show


def run_notes(run: str | Path) -> Callable[[ProgressEvent], None]:
    """The notes of one run's ingest or alignment, each on its own line: "  <run>: <message>"."""
    name = Path(run).name

    def show(event: ProgressEvent) -> None:
        if event.kind == "note":
            click.echo(f"  {name}: {event.message}", err=True)

    return show


__all__ = ["CampaignBar", "CampaignLog", "Eta", "campaign_progress", "report_progress", "run_notes",
           "simulate_progress", "stage_line"]
