"""The one progress protocol: stages report what they are doing; only the CLI draws it.

A stage takes ``progress: Progress | None`` and calls it with a :class:`ProgressEvent`
at each step. It never prints. The CLI passes a drawer (``fusionctl.cli._progress``) or
nothing; library callers and workers pass nothing, or their own callable.

Who sends what:

- ``ingest`` / ``align`` (a run's ingest, pose-table ingest, alignment): a "note" per step
  starting (``message``: "reading rtde (raw/rtde.csv, ur-rtde)").
- ``simulate`` (``simulate_campaign``): a "step" per run simulated (``item``: the run,
  ``done`` of ``total``).
- ``report`` (``report_campaign``): a "step" per run report starting (``item``: the run).
- the campaign (``run_campaign``, ``run_demo``): per planned stage a "state" event with
  ``status`` "pending", then one "start" (``stage`` "campaign", ``message``: the pipeline,
  ``total``: the stages); then a "state" event at each change of a stage (``stage``: its
  name, e.g. "estimate-ekf"; ``item``: its run, "" for a campaign-level stage; ``status``:
  running, skipped, computed, failed or blocked; ``seconds``: its wall time), and a "tick"
  while stages run and nothing changes.
- ``copy-in`` (a run folder outside the campaign root copied in): a "note" per run copied.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class ProgressEvent:
    """One step of a stage: ``done`` of ``total`` (0 when unknown) items of ``stage``.

    ``kind``: "start" (a phase begins, ``total`` known), "step" (an item finished or begins,
    as the sender documents), "note" (a message for its own line, ``message``), "tick"
    (nothing new, the clock moved), "state" (``item``'s stage ``stage`` is now ``status``,
    after ``seconds`` of wall time).
    """

    stage: str
    kind: str = "step"
    done: int = 0
    total: int = 0
    item: str = ""
    message: str = ""
    status: str = ""
    seconds: float = 0.0


class Progress(Protocol):
    def __call__(self, event: ProgressEvent) -> None: ...


def emit(progress: Progress | None, stage: str, kind: str = "step", *, done: int = 0, total: int = 0,
         item: str = "", message: str = "", status: str = "", seconds: float = 0.0) -> None:
    """Send one event to ``progress`` when there is one."""
    if progress is not None:
        progress(ProgressEvent(stage, kind, done, total, item, message, status, seconds))


def say_to(progress: Progress | None, stage: str) -> Callable[[str], None]:
    """A ``say(message)`` that sends each message as a "note" of ``stage`` (nothing without ``progress``)."""
    def say(message: str) -> None:
        emit(progress, stage, "note", message=message)

    return say


__all__ = ["Progress", "ProgressEvent", "emit", "say_to"]
