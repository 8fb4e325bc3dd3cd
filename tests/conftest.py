"""Test-wide settings, applied before any test module imports JAX.

XLA compile time dominates every JAX test on a 2-core CPU: unless XLA_FLAGS is already set, the
suite compiles with XLA:CPU's fast-compile options (no fusion emitters, optimisation level 0, no
expensive LLVM passes; about half the compile time, results within the tests' tolerances). The
same flags `parity check` uses by default (parity.check.FAST_COMPILE_FLAGS).
"""

import os

import pytest

from parity.check import FAST_COMPILE_FLAGS as TEST_XLA_FLAGS  # numpy-only import: JAX not loaded

os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)

HEAVY = os.environ.get("PM_FULL") == "1" or os.environ.get("PM_PARITY_FULL") == "1"


def pytest_collection_modifyitems(config, items):
    """Tests marked `heavy` (extra XLA compiles that re-prove what a cheaper test in the suite
    already shows) run only with PM_FULL=1 (or PM_PARITY_FULL=1): the suite stays within the
    CI time on 2 cores."""
    if HEAVY:
        return
    skip = pytest.mark.skip(reason="heavy (extra XLA compiles, minutes on 2 CPUs): set PM_FULL=1")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)
