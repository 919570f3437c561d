"""The one progress protocol: stages report what they are doing; only the CLI draws it.

A stage takes ``progress: Progress | None`` and calls it with a :class:`ProgressEvent`
at each step. It never prints. The CLI passes a drawer (``fusionctl.cli._progress``) or
nothing; library callers and workers pass nothing, or their own callable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class ProgressEvent:
    """One step of a stage: ``done`` of ``total`` (0 when unknown) items of ``stage``.

    ``kind``: "start" (a phase begins, ``total`` known), "step" (an item finished), "note"
    (a message for its own line, ``message``), "tick" (nothing new, the clock moved).
    """

    stage: str
    kind: str = "step"
    done: int = 0
    total: int = 0
    item: str = ""
    message: str = ""


class Progress(Protocol):
    def __call__(self, event: ProgressEvent) -> None: ...


def emit(progress: Progress | None, stage: str, kind: str = "step", *, done: int = 0, total: int = 0,
         item: str = "", message: str = "") -> None:
    """Send one event to ``progress`` when there is one."""
    if progress is not None:
        progress(ProgressEvent(stage, kind, done, total, item, message))


__all__ = ["Progress", "ProgressEvent", "emit"]
