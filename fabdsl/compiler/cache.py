"""On-disk cache of solved M-step expressions.

`sympy.solve` has no timeout and can take seconds; its results pickle (lambdified functions
do not), so the solved expressions are cached across processes and re-lambdified on load.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
from pathlib import Path

CACHE_VERSION = "3"  # bump whenever the derivation changes what it stores


def cache_dir() -> Path | None:
    """``$FABDSL_CACHE_DIR``, else ``$XDG_CACHE_HOME/fabdsl``, else ``~/.cache/fabdsl``;
    None when the variable is set to an empty string (caching off)."""
    env = os.environ.get("FABDSL_CACHE_DIR")
    if env is not None:
        return Path(env) if env else None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "fabdsl"


def _path(key: str) -> Path | None:
    root = cache_dir()
    if root is None:
        return None
    digest = hashlib.sha256((CACHE_VERSION + key).encode()).hexdigest()[:32]
    return root / f"{digest}.pickle"


def load(key: str):
    """The cached value for `key`, or None (a missing or unreadable entry is a miss)."""
    path = _path(key)
    if path is None or not path.exists():
        return None
    try:
        with path.open("rb") as fh:
            stored_key, value = pickle.load(fh)
    except Exception:  # a corrupt entry is only a miss
        return None
    return value if stored_key == key else None


def store(key: str, value) -> None:
    """Write atomically; a cache that cannot be written is silently skipped."""
    path = _path(key)
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("wb", dir=path.parent, delete=False) as fh:
            pickle.dump((key, value), fh)
        os.replace(fh.name, path)
    except OSError:
        pass
