"""Shared fixtures: paths to the real vendor files copied from shared/fixtures/real."""

from pathlib import Path

import pytest

from tests.support import REAL
from tests.support.slow import is_slow_fixture, slow_setup



@pytest.fixture
def real_dir() -> Path:
    return REAL


# --- golden files (tests/golden/README.md) ---------------------------------------------------

def pytest_addoption(parser):
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="Rewrite tests/golden/*.json from this run instead of comparing with them.")


@pytest.fixture(scope="session")
def update_golden(request) -> bool:
    return bool(request.config.getoption("--update-golden"))


@pytest.fixture(scope="session")
@slow_setup
def golden_campaign(tmp_path_factory) -> Path:
    """The golden campaign (tests/golden/campaign.toml), simulated and processed once per session."""
    from tests.support.golden import build_campaign

    root = tmp_path_factory.mktemp("golden") / "campaign"
    build_campaign(root)
    return root


# --- simulated runs shared by the whole session (tests/support/simulated.py) -----------------

@pytest.fixture(scope="session")
def simulated(tmp_path_factory):
    """The session's cache of simulated runs: ``simulated.copy(dest, path, feed, seed=...)``."""
    from tests.support.simulated import SimulatedRuns

    return SimulatedRuns(tmp_path_factory.mktemp("simulated"))


# --- the slow mark (tests/support/slow.py) ---------------------------------------------------------

def pytest_collection_modifyitems(config, items):
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(is_slow_fixture(d.func) for chain in defs for d in chain):
            item.add_marker(pytest.mark.slow)
