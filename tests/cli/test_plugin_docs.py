"""docs/plugins.md documents the whole public plugin surface (fusionctl.plugin.__all__)."""

from __future__ import annotations

import re
from pathlib import Path

import fusionctl.plugin as plugin

DOC = Path(__file__).parents[2] / "docs" / "plugins.md"


def documented_names(text: str) -> set[str]:
    """The names in the first column of the surface table of docs/plugins.md ('| `name` | ...')."""
    section = text.split("## The surface", 1)[1]
    return set(re.findall(r"^\| `([A-Za-z_][A-Za-z0-9_]*)` \|", section, flags=re.M))


def test_every_public_plugin_name_is_documented():
    missing = sorted(set(plugin.__all__) - documented_names(DOC.read_text(encoding="utf-8")))
    assert not missing, f"docs/plugins.md's surface table lacks {missing}"


def test_the_surface_table_names_only_public_names():
    extra = sorted(documented_names(DOC.read_text(encoding="utf-8")) - set(plugin.__all__))
    assert not extra, f"docs/plugins.md documents {extra}, which fusionctl.plugin.__all__ does not export"


def test_the_check_reads_the_table_rows_only():
    text = "## 1\n| `Hidden` | x |\n## The surface\n| name | what |\n|---|---|\n| `run_ekf` | the EKF |\n`Estimate`\n"
    assert documented_names(text) == {"run_ekf"}
