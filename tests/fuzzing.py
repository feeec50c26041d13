"""Shared settings of the property-based runs (tests/test_fuzz.py, tests/test_fuzz_models.py).

By default a run is bounded and the same on every clone (``derandomize``); on demand::

    FABDSL_FUZZ=long python -m pytest tests/test_fuzz*.py     # 10x the examples, random
    FABDSL_FUZZ_EXAMPLES=500 python -m pytest tests/test_fuzz*.py

``FABDSL_FUZZ_TALLY=path.json`` writes the counts of inputs tried and handled cleanly.
"""

from __future__ import annotations

import collections
import json
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

LONG = os.environ.get("FABDSL_FUZZ") == "long"
SCALE = 10 if LONG else 1


def examples(default: int) -> int:
    """How many examples a test runs: `default`, ten times it when long, or the count
    FABDSL_FUZZ_EXAMPLES asks for."""
    return int(os.environ.get("FABDSL_FUZZ_EXAMPLES", default * SCALE))


def fuzz_settings(default: int):
    """hypothesis settings of a fuzz test of `default` examples (see the module's notes)."""
    return settings(max_examples=examples(default), deadline=None, derandomize=not LONG,
                    database=None, suppress_health_check=list(HealthCheck))


def tally_fixture(counter: collections.Counter):
    """A module-scoped autouse fixture yielding `counter`, written to FABDSL_FUZZ_TALLY at
    the end of the module when that is set."""

    @pytest.fixture(scope="module", autouse=True)
    def tally():
        yield counter
        path = os.environ.get("FABDSL_FUZZ_TALLY")
        if path:
            Path(path).write_text(json.dumps(dict(sorted(counter.items())), indent=1))

    return tally
