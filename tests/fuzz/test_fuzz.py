"""Property-based tests of every parser and decoder (targets in ``targets.py``).

Fed anything, cloudvslam raises only its own errors; valid inputs round-trip. This is the fast
subset (200 derandomized examples per target); ``python -m bench.bench_fuzz`` runs 10,000+.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

try:
    from hypothesis import HealthCheck, given, settings
except ImportError:  # the test extra installs it; under CI=true its absence is a failure
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        raise
    pytest.skip("hypothesis is not installed (pip install -e '.[test]')", allow_module_level=True)


def load_targets():
    """``targets.py`` by path: works whatever pytest's import mode (the folder is no package)."""
    name = "cloudvslam_fuzz_targets"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("targets.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


TARGETS = load_targets().all_targets()
FAST = settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
    ],
)


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_only_cloudvslam_errors_and_round_trips(name):
    target = TARGETS[name]

    @FAST
    @given(target.strategy)
    def property_holds(value):
        target.run(value)

    property_holds()
