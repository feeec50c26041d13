"""Generated modules of jitted functions, kept on disk so numba's cache can serve them.

numba's ``cache=True`` needs a function defined in a real source file: it keys its cache
on the file (path, modification time, size) and the function's name. Functions compiled
from an exec'd string cannot be cached, so a kernel generated at run time (from a family's
sympy expressions, or a driver specialised on its emission reader) would be compiled again
in every process. :func:`load` writes such a module's text to a file named by a hash of
the text, imports it from there, and so lets numba cache what it compiles in it.

The text is the key: a module whose file exists with other content (corrupt, or left by
another version) is written again before it is imported, and a file that cannot be
written or imported falls back to an in-memory module (compiled in this process, as
without a cache). The text sees ``_CACHE``, True when it was loaded from a file, to pass
to ``numba.njit(cache=_CACHE)``.

This module imports neither numba nor any other part of fabdsl: the compiler and the
engine both use it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile
import threading
import types
from pathlib import Path

PREFIX = "fabdsl_generated_"  # the modules' names, and their files': PREFIX + hash
_lock = threading.Lock()


def module_name(text: str) -> str:
    """The name, and file stem, of the module made from `text`."""
    return PREFIX + hashlib.sha256(text.encode()).hexdigest()[:32]


def load(text: str, directory: Path | str | None, namespace: dict | None = None
         ) -> types.ModuleType:
    """The module made from `text`: imported from a file in `directory`, or in memory.

    Parameters
    ----------
    text : str
        Python source of the module.
    directory : path or None
        Where its file is kept (created if needed); None for an in-memory module, whose
        functions numba compiles again in each process.
    namespace : dict, optional
        Names the text may use besides its own imports; only for an in-memory module (a
        module loaded from a file must be self-contained, since numba's cache of it is
        used by other processes).

    Returns
    -------
    types.ModuleType
        Registered in ``sys.modules`` under :func:`module_name` when it comes from a
        file, so that other generated modules can import it by that name.
    """
    name = module_name(text)
    with _lock:
        known = sys.modules.get(name)
        if known is not None and getattr(known, "_CACHE", False):
            return known
        if directory is not None and not namespace:
            module = _from_file(text, Path(directory), name)
            if module is not None:
                return module
        return _in_memory(text, name, namespace or {})


def _in_memory(text: str, name: str, namespace: dict) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(namespace)
    module._CACHE = False
    exec(compile(text, f"<{name}>", "exec"), module.__dict__)  # noqa: S102
    return module


def _from_file(text: str, directory: Path, name: str) -> types.ModuleType | None:
    """Import `text` from directory/name.py, writing the file first unless it holds
    exactly `text`; None if it cannot be written or imported."""
    path = directory / f"{name}.py"
    try:
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            _write(path, text)
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        module._CACHE = True
        sys.modules[name] = module
        spec.loader.exec_module(module)
    except Exception:  # unwritable, unreadable, or a file changed under us: no cache
        sys.modules.pop(name, None)
        return None
    return module


def drop_cache(module: types.ModuleType) -> bool:
    """Turn numba's disk cache off for every jitted function of `module` (this process
    only); whether any had it on. For a caller whose first call failed: numba raises on
    a corrupt cache file instead of compiling, so the caller retries without it."""
    dropped = False
    for value in list(vars(module).values()):
        cache = getattr(value, "_cache", None)
        if cache is not None and type(cache).__name__ != "NullCache":
            from numba.core.caching import NullCache

            value._cache = NullCache()
            dropped = True
    return dropped


def call(module: types.ModuleType, fn, *args):
    """``fn(*args)``, retried once with `module`'s disk cache off if it fails (a corrupt
    or unreadable cache file); the second failure is raised."""
    try:
        return fn(*args)
    except Exception:
        if not drop_cache(module):
            raise
    return fn(*args)


def _write(path: Path, text: str) -> None:
    """Atomically: a process importing the file never sees it half written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", encoding="utf-8", dir=path.parent, suffix=".tmp",
                                     delete=False) as fh:
        fh.write(text)
    os.replace(fh.name, path)
