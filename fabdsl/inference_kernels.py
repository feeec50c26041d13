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

numba is imported, and the kernels compiled (cached on disk as numba caches), on the
first call, never at import.
"""

from __future__ import annotations

import threading

import numpy as np

TINY = 1e-300  # the floor of a step's normaliser, as the engine's forward-backward's

_lock = threading.Lock()
_compiled: dict = {}


def numba_available() -> bool:
    """Whether numba can be imported (a broken install counts as absent)."""
    from .engine import fb_compiled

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

def _filter_py(log_e, p0, A, index, lengths, alpha, log_z):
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
                        prior += alpha[i, t - 1, h] * A[m, h, j]
                a[j] = prior * np.exp(log_e[i, t, j] - shift)
                c += a[j]
            if c < 1e-300:
                c = 1e-300
            for j in range(K):
                alpha[i, t, j] = a[j] / c
            total += np.log(c) + shift
        log_z[i] = total


def _viterbi_py(log_e, log_p0, log_AT, index, lengths, path, log_prob):
    # log_AT[m, j, h] = log p(s_t = j | s_{t-1} = h): the inner loop runs along a row
    n, T, K = log_e.shape
    delta = np.empty((T, K))
    for i in range(n):
        L = lengths[i]
        for k in range(K):
            delta[0, k] = log_p0[k] + log_e[i, 0, k]
        for t in range(1, L):
            m = index[i, t]
            for j in range(K):
                best = -np.inf
                for h in range(K):
                    v = delta[t - 1, h] + log_AT[m, j, h]
                    if v > best:
                        best = v
                delta[t, j] = best + log_e[i, t, j]
        s = 0
        for k in range(1, K):
            if delta[L - 1, k] > delta[L - 1, s]:
                s = k
        log_prob[i] = delta[L - 1, s]
        path[i, L - 1] = s
        # back through the stored deltas: the argmax is taken once per step, not K times
        for t in range(L - 1, 0, -1):
            m = index[i, t]
            best = -np.inf
            arg = 0
            for h in range(K):
                v = delta[t - 1, h] + log_AT[m, s, h]
                if v > best:
                    best = v
                    arg = h
            s = arg
            path[i, t - 1] = s


def _kernel(name: str):
    if name not in _compiled:
        with _lock:
            if name not in _compiled:
                import numba

                fn = {"filter": _filter_py, "viterbi": _viterbi_py}[name]
                _compiled[name] = numba.njit(cache=True, nogil=True)(fn)
    return _compiled[name]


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
    _kernel("filter")(log_e, np.exp(np.asarray(log_p0, dtype=np.float64)),
                      np.ascontiguousarray(A, dtype=np.float64), _index(index, A, (n, T)),
                      np.asarray(lengths, dtype=np.int64), alpha, log_z)
    return alpha, log_z


def viterbi_compiled(log_e, log_p0, A, index, lengths) -> tuple[np.ndarray, np.ndarray]:
    """`viterbi_numpy` compiled: the same path (ties to the lowest state) and log_prob."""
    log_e = np.ascontiguousarray(log_e, dtype=np.float64)
    n, T, K = log_e.shape
    with np.errstate(divide="ignore"):
        log_AT = np.ascontiguousarray(np.log(A).transpose(0, 2, 1))
    path = np.full((n, T), -1, dtype=np.int64)
    log_prob = np.zeros(n)
    _kernel("viterbi")(log_e, np.asarray(log_p0, dtype=np.float64), log_AT,
                       _index(index, A, (n, T)), np.asarray(lengths, dtype=np.int64), path,
                       log_prob)
    return path, log_prob
