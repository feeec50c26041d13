"""The recursions of posterior inference on a chain with given parameters: the forward
filter and Viterbi's max-product, in numpy (vectorised over sequences, a loop over time
steps only) and compiled with numba (a loop per sequence, used when numba is installed).

Both take the chain in the form the compiled E-step takes it
(`fabdsl.engine.fb_compiled.forward_backward_indexed`): per-step log emissions
``log_e`` (n, T, K), the log initial distribution ``log_p0`` (K,), a stack of transition
matrices ``A`` (M, K, K) and the (n, T) index of each step's matrix (None when M = 1),
and the sequences' ``lengths``. The filter is scaled (each step's posterior normalised,
the log normalisers summed), Viterbi runs in log space: neither underflows, whatever the
length. Smoothing is the engine's forward-backward kernel and has no recursion here.

The compiled Viterbi's recursions are written once, in `fabdsl.engine.viterbi_passes`,
with the emission reader as their parameter: `viterbi_entries` generates them with a
reader into a module numba caches on disk, and `run_viterbi` runs such a module (the
two-thread split of a long sequence included). This module's reader (`source`, `emit`)
reads the (n, T, K) array; `fabdsl.inference_fused` builds one that evaluates a
family's log-density inside the recursions.

numba is imported, and the kernels compiled (cached on disk as numba caches), on the
first call, never at import.
"""

from __future__ import annotations

import hashlib
import os
import sys
import threading
import types
from functools import cache
from pathlib import Path

import numpy as np

TINY = 1e-300  # the floor of a step's normaliser, as the engine's forward-backward's
# From this many steps a sequence's Viterbi runs on two threads (`viterbi_compiled`):
# below, starting a thread costs more than half the recursion saves
SPLIT_MIN = 2**15

_lock = threading.Lock()
_compiled: dict = {}


def numba_available() -> bool:
    """Whether numba can be imported (a broken install counts as absent)."""
    from . import fb_compiled

    return fb_compiled.available()


# ---- numpy: vectorised over sequences ---------------------------------------------------------

def _step_matrices(A: np.ndarray, index: np.ndarray | None, t: int) -> np.ndarray:
    """Each sequence's matrix into step t: (n, K, K), or (1, K, K) when M = 1."""
    if index is None or A.shape[0] == 1:
        return A[:1]
    return A[index[:, t]]


def filter_numpy(log_e, log_p0, A, index, lengths) -> tuple[np.ndarray, np.ndarray]:
    """Scaled forward filter: (alpha (n, T, K), log_z (n,)); alpha is p(s_t | steps <= t),
    zero past each sequence's length, log_z the log-likelihood of each sequence."""
    n, T, K = log_e.shape
    mask = np.arange(T)[None, :] < lengths[:, None]
    shift = log_e.max(axis=-1)
    shift = np.where(np.isfinite(shift) & mask, shift, 0.0)
    alpha = np.zeros((n, T, K))
    a = np.exp(log_p0)[None, :] * np.exp(log_e[:, 0] - shift[:, 0, None])
    c = np.maximum(a.sum(axis=-1), TINY)
    alpha[:, 0] = a / c[:, None]
    log_z = np.log(c) + shift[:, 0]
    prev = alpha[:, 0]
    for t in range(1, T):
        At = _step_matrices(A, index, t)
        prior = prev @ At[0] if At.shape[0] == 1 else np.einsum("ni,nij->nj", prev, At)
        a = prior * np.exp(log_e[:, t] - shift[:, t, None])
        c = np.maximum(a.sum(axis=-1), TINY)
        valid = mask[:, t]
        prev = np.where(valid[:, None], a / c[:, None], prev)
        alpha[:, t] = np.where(valid[:, None], prev, 0.0)
        log_z += np.where(valid, np.log(c) + shift[:, t], 0.0)
    return alpha, log_z


def viterbi_numpy(log_e, log_p0, A, index, lengths) -> tuple[np.ndarray, np.ndarray]:
    """Max-product in log space: (path (n, T) int, -1 past each length; log_prob (n,),
    the log joint probability of each sequence's MAP path and its data)."""
    n, T, K = log_e.shape
    with np.errstate(divide="ignore"):
        log_A = np.log(A)
    delta = log_p0[None, :] + log_e[:, 0]
    back = np.zeros((n, T, K), dtype=np.int32)  # back[i, t, j]: best state at t-1 into j
    ends = np.zeros((n, K))  # delta at each sequence's last step
    last = lengths - 1
    ends[last == 0] = delta[last == 0]
    for t in range(1, T):
        cand = delta[:, :, None] + _step_matrices(log_A, index, t)  # (n, K_from, K_to)
        best = cand.argmax(axis=1)
        back[:, t] = best
        new = np.take_along_axis(cand, best[:, None, :], axis=1)[:, 0] + log_e[:, t]
        delta = np.where((t <= last)[:, None], new, delta)
        ends[last == t] = delta[last == t]
    state = ends.argmax(axis=1)
    log_prob = ends[np.arange(n), state]
    path = np.full((n, T), -1, dtype=np.int64)
    rows = np.arange(n)
    for t in range(T - 1, -1, -1):
        inside = t <= last
        path[inside, t] = state[inside]
        if t > 0:  # the state at t - 1 of the sequences whose path runs through t
            state = np.where(inside, back[rows, t, state], state)
    return path, log_prob


# ---- numba: one sequence at a time ----------------------------------------------------------

def _filter_py(log_e, p0, AT, index, lengths, alpha, log_z):
    # AT[m, j, h] = p(s_t = j | s_{t-1} = h): the inner loop runs along a row
    n, T, K = log_e.shape
    a = np.empty(K)
    for i in range(n):
        L = lengths[i]
        total = 0.0
        for t in range(L):
            shift = -np.inf
            for k in range(K):
                if log_e[i, t, k] > shift:
                    shift = log_e[i, t, k]
            if not np.isfinite(shift):
                shift = 0.0
            c = 0.0
            m = index[i, t]
            for j in range(K):
                if t == 0:
                    prior = p0[j]
                else:
                    prior = 0.0
                    for h in range(K):
                        prior += alpha[i, t - 1, h] * AT[m, j, h]
                a[j] = prior * np.exp(log_e[i, t, j] - shift)
                c += a[j]
            if c < 1e-300:
                c = 1e-300
            for j in range(K):
                alpha[i, t, j] = a[j] / c
            total += np.log(c) + shift
        log_z[i] = total


def _kernel(name: str):
    """The compiled filter (numba caches it beside this file)."""
    if name not in _compiled:
        with _lock:
            if name not in _compiled:
                import numba

                _compiled[name] = numba.njit(cache=True, nogil=True)(_filter_py)
    return _compiled[name]


# ---- the compiled Viterbi: one recursion source (viterbi_passes), a reader per route -------

# numba options of the array reader's functions (see viterbi_passes): "always" inlines
# the read into the recursions, as the fused reader's evaluation is
_ARRAY_JIT = """{
    "source": {},
    "emit": {"inline": "always"},
}"""

# The lines after the recursions and the reader in a generated module: every function
# named in the recursions' and the reader's _JIT jitted, to be cached with it
_WRAP = """
import numba as _numba

for _name, _options in {**_JIT, **READER_JIT}.items():
    globals()[_name] = _numba.njit(nogil=True, cache=_CACHE, **_options)(globals()[_name])
"""


def source(data, i):
    """The array reader: sequence i's rows of the log-emission array data[0]."""
    return (data[0][i],)


def emit(src, t, k):
    """The array reader: step t's log emission of state k."""
    return src[0][t, k]


def viterbi_entries(reader: str, directory: Path | None,
                    namespace: dict | None = None) -> types.ModuleType:
    """The Viterbi recursions (`fabdsl.engine.viterbi_passes`) instantiated for a reader.

    Parameters
    ----------
    reader : str
        Python source defining ``source`` and ``emit`` as plain Python functions, with any
        names they use, and ``READER_JIT`` (name -> numba options of each function to
        jit, those two included); see `fabdsl.engine.fb_driver.reader_text`. The text is
        the key of the module.
    directory : path or None
        Where the generated module is kept, so that numba caches its compilation (once
        per machine); None: in memory, compiled again in each process.
    namespace : dict, optional
        Objects the reader uses without importing them (forces an in-memory module).

    Returns
    -------
    types.ModuleType
        The generated module; `run_viterbi` runs it.
    """
    from . import fb_modules

    text = (f"# generated by fabdsl.engine.decoding from viterbi_passes.py and a reader; "
            f"{_stamp()}\n{_passes_text()}\n\n# --- the reader\n{reader}\n{_WRAP}")
    return fb_modules.load(text, directory, namespace)


@cache
def _stamp() -> str:
    """What the generated code depends on besides its text: numba and Python."""
    import numba

    return hashlib.sha256(f"{numba.__version__} {sys.version}".encode()).hexdigest()[:16]


@cache
def _passes_text() -> str:
    from .fb_driver import options_known

    return options_known((Path(__file__).parent / "viterbi_passes.py").read_text(
        encoding="utf-8"))


def _array_module() -> types.ModuleType:
    """The recursions with the array reader (cached where the compiled E-step is)."""
    if "viterbi" not in _compiled:
        from . import fb_compiled, fb_driver

        with _lock:
            if "viterbi" not in _compiled:
                reader = fb_driver.reader_text(source, emit, jit=_ARRAY_JIT)
                _compiled["viterbi"] = viterbi_entries(reader, fb_compiled._kernel_dir())
    return _compiled["viterbi"]


def _index(index, A, shape) -> np.ndarray:
    if index is None or A.shape[0] == 1:
        return np.zeros(shape, dtype=np.int64)
    return np.ascontiguousarray(index, dtype=np.int64)


def filter_compiled(log_e, log_p0, A, index, lengths) -> tuple[np.ndarray, np.ndarray]:
    """`filter_numpy` compiled: the same results to rounding."""
    log_e = np.ascontiguousarray(log_e, dtype=np.float64)
    n, T, K = log_e.shape
    alpha = np.zeros((n, T, K))
    log_z = np.zeros(n)
    AT = np.ascontiguousarray(np.asarray(A, dtype=np.float64).transpose(0, 2, 1))
    _kernel("filter")(log_e, np.exp(np.asarray(log_p0, dtype=np.float64)), AT,
                      _index(index, A, (n, T)),
                      np.asarray(lengths, dtype=np.int64), alpha, log_z)
    return alpha, log_z


def viterbi_compiled(log_e, log_p0, A, index, lengths,
                     split_min: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`viterbi_numpy` compiled: the same path (ties to the lowest state) and log_prob.

    A sequence of at least `split_min` steps (default `SPLIT_MIN`) runs on two threads:
    see `run_viterbi`."""
    log_e = np.ascontiguousarray(log_e, dtype=np.float64)
    return run_viterbi(_array_module(), (log_e,), log_e.shape[:2], log_p0, A, index,
                       lengths, split_min)


def run_viterbi(module: types.ModuleType, data: tuple, shape: tuple[int, int], log_p0, A,
                index, lengths, split_min: int | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """The MAP path and its log-probability, by the recursions of `module` (one of
    `viterbi_entries`) on the reader's arrays `data`.

    A sequence of at least `split_min` steps (default `SPLIT_MIN`; on a machine with two
    cores or more) runs on two threads: one runs the max-product forward over its first
    half while the other runs it backward (the best continuation of each state) over the
    second, the path's state at the middle is the best of their sums, and each thread
    then traces its half from there. The same path up to ties between equally probable
    paths, in about half the time.

    Parameters
    ----------
    module
        The generated recursions with a reader.
    data : tuple
        The reader's arrays, handed to its ``source``.
    shape : (n, T)
        Sequences and steps.
    log_p0, A, index, lengths
        As for `viterbi_numpy`.
    split_min : int, optional
        Steps from which a sequence runs on two threads.

    Returns
    -------
    path : (n, T) int
        -1 past each length.
    log_prob : (n,) float
    """
    from . import fb_modules

    n, T = shape
    with np.errstate(divide="ignore"):
        log_A = np.ascontiguousarray(np.log(A), dtype=np.float64)
    log_AT = np.ascontiguousarray(log_A.transpose(0, 2, 1))
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    index = _index(index, A, (n, T))
    lengths = np.asarray(lengths, dtype=np.int64)
    path = np.full((n, T), -1, dtype=np.int64)
    log_prob = np.zeros(n)
    split = split_rows(lengths, split_min)
    fb_modules.call(module, module._viterbi, data, log_p0, log_A, log_AT, index,
                    np.where(split, 0, lengths), path, log_prob)
    for i in np.flatnonzero(split):
        # a corrupt cache file of a split entry is retried without the cache, as above
        log_prob[i] = fb_modules.call(module, _viterbi_split, module, data, int(i), log_p0,
                                      log_A, log_AT, index[i], int(lengths[i]), path[i])
    return path, log_prob


def split_rows(lengths: np.ndarray, split_min: int | None = None) -> np.ndarray:
    """(n,) bool: the sequences whose Viterbi runs on two threads (at least `split_min`
    steps, default `SPLIT_MIN`, on a machine with two cores or more)."""
    split_min = SPLIT_MIN if split_min is None else split_min
    if (os.cpu_count() or 1) < 2:
        return np.zeros(len(lengths), dtype=bool)
    return np.asarray(lengths) >= max(split_min, 2)


def _viterbi_split(module, data, i, log_p0, log_A, log_AT, idx, L, path) -> float:
    """Sequence i's Viterbi on two threads (see `run_viterbi`)."""
    m = L // 2
    K = len(log_p0)
    delta, beta = np.empty((m + 1, K)), np.empty((L - m, K))
    _in_threads((module._split_forward, (data, i, log_p0, log_AT, idx, m, delta)),
                (module._split_backward, (data, i, log_A, idx, m, L, beta)))
    total = delta[m] + beta[0]
    s = int(np.argmax(total))
    _in_threads((module._trace_back, (delta, log_AT, idx, m, s, path)),
                (module._trace_forward, (beta, log_A, idx, m, L, s, path)))
    return float(total[s])


def _in_threads(*calls) -> None:
    """Run compiled (GIL-free) calls at once, one thread each; the first on this one. An
    exception in another thread is raised here (after all have finished), not lost."""
    errors: list[BaseException] = []

    def guarded(fn, args):
        try:
            fn(*args)
        except BaseException as exc:  # handed to the calling thread below
            errors.append(exc)

    threads = [threading.Thread(target=guarded, args=call) for call in calls[1:]]
    for th in threads:
        th.start()
    fn, args = calls[0]
    try:
        fn(*args)
    finally:
        for th in threads:
            th.join()
    if errors:
        raise errors[0]
