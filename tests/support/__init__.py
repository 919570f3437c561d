"""Helpers shared by the test suite: simulated-run factories, subprocess environment, golden
files, bag writers, fuzzing strategies. Import as ``tests.support.<module>``."""

from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
REPO = TESTS.parent
FIXTURES = TESTS / "fixtures"
REAL = FIXTURES / "real"
BAD_INPUTS = TESTS / "bad_inputs"
GOLDEN_DIR = TESTS / "golden"
