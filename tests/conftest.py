"""Shared fixtures: the solved-expression cache goes to a per-session folder, so tests
neither read nor write the user's cache."""

import pytest


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory):
    import os

    os.environ["FABDSL_CACHE_DIR"] = str(tmp_path_factory.mktemp("fabdsl-cache"))
    yield
