"""The EKF modules import each other one way: problem <- fast <- ekf (no cycle, no lazy import)."""

from __future__ import annotations

import ast
from pathlib import Path

import fusionctl.core.filters as filters

FILTERS = Path(filters.__file__).parent
# module -> the fusionctl.core.filters modules it may import
ALLOWED = {
    "ekf_compiled": set(),
    "ekf_models": set(),
    "ekf_problem": {"ekf_compiled", "ekf_models"},
    "ekf_fast": {"ekf_compiled", "ekf_models", "ekf_problem"},
    "ekf": {"ekf_compiled", "ekf_models", "ekf_problem", "ekf_fast"},
}


def filter_imports(module: str) -> set[str]:
    """The fusionctl.core.filters modules ``module`` imports, at any depth of its code."""
    tree = ast.parse((FILTERS / f"{module}.py").read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "fusionctl.core.filters":
                found |= {a.name for a in node.names}
            elif node.module.startswith("fusionctl.core.filters."):
                found.add(node.module.rsplit(".", 1)[1])
        elif isinstance(node, ast.Import):
            found |= {a.name.rsplit(".", 1)[1] for a in node.names if a.name.startswith("fusionctl.core.filters.")}
    return found


def test_the_ekf_modules_import_each_other_one_way_only():
    for module, allowed in ALLOWED.items():
        extra = filter_imports(module) - allowed
        assert not extra, f"fusionctl/core/filters/{module}.py imports {sorted(extra)}: a cycle"


def test_the_fast_back_end_reaches_the_problem_without_the_reference():
    from fusionctl.core.filters import ekf, ekf_fast, ekf_problem

    assert ekf_fast.EKFSettings is ekf_problem.EKFSettings is ekf.EKFSettings
    assert ekf.prepare is ekf_problem.prepare
