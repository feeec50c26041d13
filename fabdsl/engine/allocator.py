"""Freed memory kept for reuse, so that numpy's temporaries stop faulting in fresh pages.

An iteration makes many temporaries of (steps x states) doubles, from a few hundred KiB up.
With glibc's defaults some of them are mapped afresh from the kernel each time (and the
top of the heap is given back whenever 128 KiB are free there), so each faults its pages
in again and the kernel zeroes them. Measured on 400 x 30 steps, K = 8 (2026-12-19): a
`fd.fit` iteration of the Gaussian HMM took 289 page faults with the defaults and 5 with
the settings below; an expression over a (12000, 8) array took 0.79 ms and 0.09 ms.

The settings: blocks below `MMAP_THRESHOLD` come from the heap (larger ones, long data's
(n, T, K) arrays, are still mapped and returned when freed), and the heap is trimmed only
when more than `TRIM_THRESHOLD` is free at its top, which bounds what is kept. Setting
`M_TOP_PAD` alone does not do it: it freezes the mapping threshold at 128 KiB (measured:
188 faults per (12000, 8) temporary). Only glibc is tuned (Linux); a ``MALLOC_*_``
setting in the environment is the user's choice and is left alone.
"""

from __future__ import annotations

import ctypes
import os
import sys

MMAP_THRESHOLD = 32 << 20  # bytes: smaller blocks come from the heap (glibc's maximum)
TRIM_THRESHOLD = 64 << 20  # bytes free at the heap's top before it is given back
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)

_done = False


def keep_freed_memory() -> bool:
    """Tune glibc's malloc as above, once per process; True if this call set it.

    Each engine calls it; later calls do nothing."""
    global _done
    if _done:
        return False
    _done = True
    if not sys.platform.startswith("linux") or any(k.startswith("MALLOC_") and k.endswith("_")
                                                   for k in os.environ):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
                and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
