"""The `slow` mark, applied consistently (docs/testing.md).

A fixture that simulates, ingests or processes whole runs is decorated ``@slow_setup``;
conftest.py marks every test that requests it, directly or through another fixture,
``slow``, so the fast lane (``python -m pytest -m "not slow"``) never builds it. A single
test that takes more than a few seconds by itself carries ``@pytest.mark.slow``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)


def slow_setup(fixture_function: F) -> F:
    """Put under ``@pytest.fixture``: every test that requests this fixture is `slow`."""
    fixture_function.slow_setup = True
    return fixture_function


def is_slow_fixture(fixture_function: Callable) -> bool:
    return bool(getattr(fixture_function, "slow_setup", False)
                or getattr(getattr(fixture_function, "__wrapped__", None), "slow_setup", False))
