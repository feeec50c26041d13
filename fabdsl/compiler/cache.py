"""On-disk cache of solved M-step expressions: data, never code.

`sympy.solve` has no timeout and can take seconds, so the solved expressions are cached
across processes and re-lambdified on load. A cache file is JSON: sympy expressions are
written as trees of node names and arguments (``{"f": "Add", "a": [...]}``, symbols with
their assumptions, integers, rationals, floats as decimal strings) and read back by
looking the node name up among sympy's own classes, a fixed allow-list. Nothing in a cache
file is executed:

- not a pickle: unpickling can call any function, so a cache folder that someone else can
  write to would let them run code in every fabdsl process (issue 14);
- not ``sympy.srepr`` either, although it is text: it is read back with ``eval``
  (`sympy.sympify` and `sympy.parse_expr` evaluate Python), which is the same hazard.

A value whose nodes are not on the list is not cached (the derivation is only run again),
and a stored entry is used only if it decodes to the value's own key.

The folder is also checked (`cache_dir`): it is used only if it belongs to the current
user and neither its group nor others may write to it. A JSON entry cannot run code, but
another user could still plant wrong expressions in it; and the same folder is meant for
numba's compiled-kernel cache, which does hold pickles: `cache_dir` is the one function
to call for any cache fabdsl keeps.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path

import sympy as sp

CACHE_VERSION = "4"  # bump whenever the derivation changes what it stores (4: JSON files)


def cache_dir() -> Path | None:
    """The cache folder, or None when there is none to use.

    ``$FABDSL_CACHE_DIR``, else ``$XDG_CACHE_HOME/fabdsl``, else ``~/.cache/fabdsl``;
    None when the variable is set to an empty string (caching off), and None when the
    folder (created here if missing, mode 0700) is not a folder owned by the current user
    or is writable by its group or by others (`safe_dir`)."""
    env = os.environ.get("FABDSL_CACHE_DIR")
    if env is not None:
        if not env:
            return None
        root = Path(env)
    else:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        root = Path(base) / "fabdsl"
    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError:
        return None
    return root if safe_dir(root) else None


def safe_dir(path: Path) -> bool:
    """True for a real folder (not a link) owned by this user, not group/world-writable."""
    try:
        info = os.lstat(path)
    except OSError:
        return False
    if not stat.S_ISDIR(info.st_mode):
        return False
    if not _ours(info):
        return False
    return not info.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


def _ours(info: os.stat_result) -> bool:
    return not hasattr(os, "getuid") or info.st_uid == os.getuid()


def _path(key: str) -> Path | None:
    root = cache_dir()
    if root is None:
        return None
    digest = hashlib.sha256((CACHE_VERSION + key).encode()).hexdigest()[:32]
    return root / f"{digest}.json"


def load(key: str):
    """The cached value for `key`, or None (a missing, unreadable or foreign entry is a miss)."""
    path = _path(key)
    if path is None:
        return None
    try:
        info = os.lstat(path)
        if not stat.S_ISREG(info.st_mode) or not _ours(info):
            return None
        obj = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(obj, dict) or obj.get("key") != key:
            return None
        return decode(obj["value"])
    except Exception:  # noqa: BLE001 - any damaged entry is only a miss
        return None


def store(key: str, value) -> None:
    """Write atomically; a value that cannot be encoded, or a cache that cannot be
    written, is silently skipped."""
    path = _path(key)
    if path is None:
        return
    try:
        encoded = encode(value)
        if decode(encoded) != value:  # store only what reads back as the same value
            return
    except (TypeError, ValueError):
        return
    try:
        with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False,
                                         encoding="utf-8", suffix=".tmp") as fh:
            json.dump({"key": key, "value": encoded}, fh)
        os.replace(fh.name, path)
    except OSError:
        pass


# ---- sympy expressions as JSON trees --------------------------------------------------------

def _allowed_classes() -> dict[str, type]:
    """Node names that may appear in a cache file: sympy's core and elementary functions."""
    allowed = {}
    for name in dir(sp):
        obj = getattr(sp, name)
        if isinstance(obj, type) and issubclass(obj, sp.Basic) and obj.__module__.startswith(
                ("sympy.core.", "sympy.functions.")):
            allowed[obj.__name__] = obj
    return allowed


_ALLOWED = _allowed_classes()


def encode(value):
    """`value` (sympy expressions in lists, tuples, strings, bools, ints, None) as JSON."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return {"int": str(value)}
    if isinstance(value, list):
        return [encode(v) for v in value]
    if isinstance(value, tuple):
        return {"tuple": [encode(v) for v in value]}
    if isinstance(value, sp.Basic):
        return _encode_expr(value)
    raise TypeError(f"cannot cache a {type(value).__name__}")


def _encode_expr(e: sp.Basic):
    if isinstance(e, sp.Dummy):
        raise TypeError("dummy symbols are not cached")  # identity, not name, matters
    if isinstance(e, sp.Symbol):
        return {"sym": e.name, "assume": {k: v for k, v in sorted(_assumptions(e).items())}}
    if isinstance(e, sp.Integer):
        return {"Integer": str(int(e))}
    if isinstance(e, sp.Rational):
        return {"Rational": [str(e.p), str(e.q)]}
    if isinstance(e, sp.Float):
        return {"Float": [str(e), e._prec]}
    name = type(e).__name__
    if _ALLOWED.get(name) is not type(e):
        raise TypeError(f"cannot cache the sympy node {name}")
    return {"f": name, "a": [_encode_expr(a) for a in e.args]}


def _assumptions(s: sp.Symbol) -> dict:
    orig = getattr(s, "_assumptions_orig", None)  # what the symbol was created with
    return dict(orig if orig is not None else s._assumptions0)


def decode(obj):
    """The inverse of `encode`; raises ValueError on anything it did not write."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    if not isinstance(obj, dict) or len(obj) not in (1, 2):
        raise ValueError("not a cache entry")
    if "int" in obj:
        return int(obj["int"])
    if "tuple" in obj:
        return tuple(decode(v) for v in obj["tuple"])
    return _decode_expr(obj)


def _decode_expr(obj) -> sp.Basic:
    if not isinstance(obj, dict):
        raise ValueError("not an expression")
    if "sym" in obj:
        assume = obj.get("assume", {})
        if not all(isinstance(k, str) and isinstance(v, bool) for k, v in assume.items()):
            raise ValueError("bad assumptions")
        return sp.Symbol(str(obj["sym"]), **assume)
    if "Integer" in obj:
        return sp.Integer(int(obj["Integer"]))
    if "Rational" in obj:
        p, q = obj["Rational"]
        return sp.Rational(int(p), int(q))
    if "Float" in obj:
        text, prec = obj["Float"]
        return sp.Float(str(text), precision=int(prec))
    cls = _ALLOWED.get(obj.get("f"))
    if cls is None:
        raise ValueError(f"node {obj.get('f')!r} is not allowed")
    return cls(*(_decode_expr(a) for a in obj["a"]))
