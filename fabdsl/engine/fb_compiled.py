"""The compiled (numba) forward-backward on a precomputed log-emission array.

:func:`forward_backward_indexed` is the generic E-step for a stack of tabular transition
matrices selected per step by an index (one shared matrix, or one per previous discrete
action): the same inputs and results as
:func:`fabdsl.engine.forward_backward.forward_backward`, with the expected transition
counts reduced in the kernel. It runs the one driver of :mod:`fabdsl.engine.fb_driver`
(chunks of sequences, a long sequence split in two halves, threads) with the simplest
reader: the log emissions are read from the (n, T, K) array, and the posteriors are
written to q, which doubles as the alpha/beta store.

numba is imported, and the kernel compiled, on the first call, never at import: importing
this module is free and fabdsl works without numba. Check :func:`available` before
calling; the pure-numpy forward-backward is the fallback. The compiled kernel is cached
on disk (once per machine): in ``$NUMBA_CACHE_DIR/fabdsl`` when that is set, else in this
package's ``__pycache__`` when it is writable, as numba caches; else it is compiled in
each process.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from . import fb_driver
from .fb_driver import PARALLEL_MIN_WORK, available, chunk_count, serial_only  # noqa: F401

_chunk_starts = fb_driver.chunk_starts  # the chunking, for the tests
_starts = fb_driver.starts_of

# numba options of the reader's functions, as the passes' (see fb_passes)
_JIT = """{
    "source": {},
    "emit": {"fastmath": {"contract", "reassoc", "nsz", "arcp"}},
    "take": {},
}"""

_lock = threading.Lock()
_entries = None


# --- the reader: plain Python, jitted in the generated module (see fb_driver) ----------------


def source(data, i, L):
    """Sequence i's rows of the log-emission array data[0]."""
    return data[0][i]


def emit(le, t0, nb, lz):
    """The block's rows of the array, in the passes' layout."""
    K = le.shape[1]
    for j in range(nb):
        for k in range(K):
            lz[j * K + k] = le[t0 + j, k]


def take(le, t0, nb, post, lz, work, la, ls):
    """Nothing to reduce: the driver writes the posterior to q."""
    return


def _kernel_dir() -> Path | None:
    """Where the compiled entries are cached, as numba would (see the module's notes)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env) / "fabdsl"
    here = Path(__file__).resolve().parent / "__pycache__"
    target = here if here.is_dir() else here.parent
    return here if os.access(target, os.W_OK) else None


def _compiled_entries() -> fb_driver.Entries:
    global _entries
    if _entries is None:
        if not available():
            raise ImportError(
                "fabdsl's compiled forward-backward needs numba (pip install numba); "
                "use fabdsl.engine.forward_backward.forward_backward without it"
            )
        with _lock:
            if _entries is None:
                _entries = fb_driver.entries(
                    fb_driver.reader_text(source, emit, take, jit=_JIT,
                                          extra="TAKES = False  # see fb_passes"),
                    _kernel_dir())
    return _entries


# --- public API -----------------------------------------------------------------------------


def forward_backward_indexed(
    log_e: np.ndarray,
    log_p0: np.ndarray,
    A: np.ndarray,
    index: np.ndarray | None,
    lengths: np.ndarray,
    pair_counts: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Scaled forward-backward with tabular transitions chosen per step by an index.

    Parameters
    ----------
    log_e : (n, T, K) float
        Log emission of each step and state (any tilting already included); -inf marks an
        impossible state, but not every state of a step. Steps beyond a length are ignored.
    log_p0 : (K,) float
        Log initial distribution.
    A : (M, K, K) float
        Stack of transition matrices, ``A[m, k', k] = p(s_t = k | s_{t-1} = k')``; a single
        (K, K) matrix is taken as M = 1.
    index : (n, T) int or None
        ``index[i, t]`` is the matrix taking s_{t-1} to s_t at step t of sequence i (column
        0 unused; entries beyond a length are ignored). Ignored, and may be None, if M = 1.
    lengths : (n,) int
        Steps of each sequence, in [0, T]; a sequence of length 0 has log_z = 0.
    pair_counts : bool
        Whether to accumulate the expected transition counts.

    Returns
    -------
    q : (n, T, K) float
        Posterior marginals, zero beyond each sequence's length.
    log_z : (n,) float
        Log normaliser (log-likelihood) of each sequence.
    counts : (M, K, K) float or None
        ``sum_{i, t : index[i, t] = m} xi[i, t, k', k]``, the pairwise posteriors summed by
        matrix; None if `pair_counts` is False.

    Notes
    -----
    Equals :func:`fabdsl.engine.forward_backward.forward_backward` (same per-step max
    shift and floor on the normaliser) up to rounding. q doubles as the alpha/beta store,
    so besides the inputs and outputs only O(threads (M K^2 + BLOCK K)) scratch is used:
    nothing of size (n, T, K, K), nor a second (n, T, K).
    """
    entry = _compiled_entries()
    log_e = np.ascontiguousarray(log_e, dtype=np.float64)
    if log_e.ndim != 3:
        raise ValueError(f"log_e needs shape (n, T, K), got {log_e.shape}")
    n, T, K = log_e.shape
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    if log_p0.shape != (K,):
        raise ValueError(f"log_p0 needs shape ({K},), got {log_p0.shape}")
    lengths = fb_driver.checked_lengths(lengths, n, T)
    A, index = fb_driver.checked_transitions(A, index, lengths, K, n, T)

    # rows beyond the lengths stay zero, untouched by the kernel; it writes every other row
    q = (np.empty if n == 0 or lengths.min() == T else np.zeros)((n, T, K))
    log_z, outer, _, _ = fb_driver.run(entry, (log_e,), np.exp(log_p0), A, index, lengths,
                                       bool(pair_counts), q, ((0, K), (0, 1, K)))
    return q, log_z, (A * outer if pair_counts else None)
