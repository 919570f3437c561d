"""Child processes that import the same fusionctl as the test process, whatever sys.path holds.

A child's ``sys.path`` starts from its script's folder and site-packages, not from the
test's: a stale ``site-packages/fusionctl/`` folder (say, files a regular install left
behind before ``pip install -e``) would then shadow the code under test as a namespace
package. ``child_env`` puts the folders this process imported fusionctl and the built-in
plugins from first on the child's PYTHONPATH.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import fusionctl
import fusionctl_estimators

CLI = [sys.executable, "-c", "from fusionctl.cli import main; main()"]


def import_roots() -> list[str]:
    """The sys.path entries that fusionctl and fusionctl_estimators were imported from."""
    return list(dict.fromkeys(str(Path(m.__file__).resolve().parents[1]) for m in (fusionctl, fusionctl_estimators)))


def child_env(base: dict[str, str] | None = None, **extra: str) -> dict[str, str]:
    """``base`` (default: os.environ) plus ``extra``, with PYTHONPATH led by ``import_roots()``."""
    env = dict(os.environ if base is None else base, **extra)
    tail = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(import_roots() + tail))
    return env
