"""The JSON inputs of a report (metrics.json, registration.json, campaign.json, ...),
read with the errors a report raises: ``ReportError`` naming the file (exit 1)."""

from __future__ import annotations

import json
from pathlib import Path

from fusionctl.errors import ReportError


def read_json_object(path: Path, *, required: bool = False, hint: str = "") -> dict | None:
    """The JSON object in ``path``; None when the file is absent and not ``required``.
    Raises ReportError when it is required and absent, not JSON, not UTF-8 or not an object."""
    if not path.is_file():
        if required:
            raise ReportError(f"missing; {hint}" if hint else "missing", file=path)
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ReportError(f"not valid JSON: {exc.msg}", file=path, line=exc.lineno) from None
    except UnicodeDecodeError:
        raise ReportError("not UTF-8 text", file=path) from None
    if not isinstance(doc, dict):
        raise ReportError("expected a JSON object", file=path)
    return doc


def check_metric_table(metrics: dict, file: Path) -> None:
    """Raise ReportError unless ``metrics`` (metrics.json read from ``file``) has an
    "estimators" object whose entries are objects with an "axes" object."""
    est = metrics.get("estimators")
    if not isinstance(est, dict):
        raise ReportError("no 'estimators' object; rerun `fusionctl evaluate`", file=file, key="estimators")
    for name, entry in est.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("axes", {}), dict):
            raise ReportError("expected an object with 'axes'", file=file, key=f"estimators.{name}")
