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

import os
import threading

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


def _viterbi_py(log_e, log_p0, log_A, log_AT, index, lengths, path, log_prob):
    # log_A[m, h, j] = log p(s_t = j | s_{t-1} = h) and log_AT[m, j, h] the same: each
    # loop reads along a row
    n, T, K = log_e.shape
    delta = np.empty((T, K))
    for i in range(n):
        L = lengths[i]
        if L == 0:  # a sequence the caller splits over two threads
            continue
        _forward_py(log_e[i], log_p0, log_A, index[i], L - 1, delta)
        s = 0
        for k in range(1, K):
            if delta[L - 1, k] > delta[L - 1, s]:
                s = k
        log_prob[i] = delta[L - 1, s]
        _trace_back_py(delta, log_AT, index[i], L - 1, s, path[i])


def _forward_py(le, log_p0, log_A, idx, m, delta):
    """delta[t, j] = max over paths into (t, j) of log p(path, data up to t), t <= m."""
    K = le.shape[1]
    for k in range(K):
        delta[0, k] = log_p0[k] + le[0, k]
    for t in range(1, m + 1):
        a = log_A[idx[t]]
        for j in range(K):
            delta[t, j] = -np.inf
        # the loop over the to-state j innermost, along a row of a, and max() rather
        # than a branch: the compiler vectorises it (3 times faster at K = 8)
        for h in range(K):
            d = delta[t - 1, h]
            for j in range(K):
                delta[t, j] = max(delta[t, j], d + a[h, j])
        for j in range(K):
            delta[t, j] += le[t, j]


def _backward_py(le, log_AT, idx, m, L, beta):
    """beta[t - m, h] = max over paths from (t, h) of log p(data after t | s_t = h),
    m <= t < L."""
    K = le.shape[1]
    for k in range(K):
        beta[L - 1 - m, k] = 0.0
    for t in range(L - 2, m - 1, -1):
        a = log_AT[idx[t + 1]]  # a[j, h] = log p(j | h): the from-state innermost
        for h in range(K):
            beta[t - m, h] = -np.inf
        for j in range(K):
            g = le[t + 1, j] + beta[t + 1 - m, j]
            for h in range(K):
                beta[t - m, h] = max(beta[t - m, h], g + a[j, h])


def _trace_back_py(delta, log_AT, idx, m, s, path):
    """The path from its state s at m back to step 0 through the stored deltas: one
    argmax per step, not K."""
    K = delta.shape[1]
    path[m] = s
    for t in range(m, 0, -1):
        a = log_AT[idx[t]]
        best = -np.inf
        arg = 0
        for h in range(K):
            v = delta[t - 1, h] + a[s, h]
            if v > best:
                best = v
                arg = h
        s = arg
        path[t - 1] = s


def _trace_forward_py(le, beta, log_A, idx, m, L, s, path):
    """The path from its state s at m on to step L - 1 through the stored betas."""
    K = le.shape[1]
    path[m] = s
    for t in range(m, L - 1):
        a = log_A[idx[t + 1]]
        best = -np.inf
        arg = 0
        for j in range(K):
            v = a[s, j] + le[t + 1, j] + beta[t + 1 - m, j]
            if v > best:
                best = v
                arg = j
        s = arg
        path[t + 1] = s


def _kernel(name: str):
    if name not in _compiled:
        with _lock:
            if name not in _compiled:
                import numba

                jit = numba.njit(cache=True, nogil=True)
                for part in (_forward_py, _backward_py, _trace_back_py, _trace_forward_py):
                    globals()[part.__name__] = jit(part)  # what the kernels below call
                kernels = {"filter": jit(_filter_py), "viterbi": jit(_viterbi_py)}
                for part in (_forward_py, _backward_py, _trace_back_py, _trace_forward_py):
                    kernels[part.__name__] = globals()[part.__name__]
                _compiled.update(kernels)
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
    AT = np.ascontiguousarray(np.asarray(A, dtype=np.float64).transpose(0, 2, 1))
    _kernel("filter")(log_e, np.exp(np.asarray(log_p0, dtype=np.float64)), AT,
                      _index(index, A, (n, T)),
                      np.asarray(lengths, dtype=np.int64), alpha, log_z)
    return alpha, log_z


def viterbi_compiled(log_e, log_p0, A, index, lengths,
                     split_min: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`viterbi_numpy` compiled: the same path (ties to the lowest state) and log_prob.

    A sequence of at least `split_min` steps (default `SPLIT_MIN`; on a machine with two
    cores or more) runs on two threads: one runs the max-product forward over its first
    half while the other runs it backward (the best continuation of each state) over the
    second, the path's state at the middle is the best of their sums, and each thread
    then traces its half from there. The same path up to ties between equally probable
    paths, in about half the time."""
    log_e = np.ascontiguousarray(log_e, dtype=np.float64)
    n, T, K = log_e.shape
    with np.errstate(divide="ignore"):
        log_A = np.ascontiguousarray(np.log(A), dtype=np.float64)
    log_AT = np.ascontiguousarray(log_A.transpose(0, 2, 1))
    log_p0 = np.asarray(log_p0, dtype=np.float64)
    index = _index(index, A, (n, T))
    lengths = np.asarray(lengths, dtype=np.int64)
    path = np.full((n, T), -1, dtype=np.int64)
    log_prob = np.zeros(n)
    split = split_rows(lengths, split_min)
    _kernel("viterbi")(log_e, log_p0, log_A, log_AT, index, np.where(split, 0, lengths),
                       path, log_prob)
    for i in np.flatnonzero(split):
        log_prob[i] = _viterbi_split(log_e[i], log_p0, log_A, log_AT, index[i],
                                     int(lengths[i]), path[i])
    return path, log_prob


def split_rows(lengths: np.ndarray, split_min: int | None = None) -> np.ndarray:
    """(n,) bool: the sequences whose Viterbi runs on two threads (at least `split_min`
    steps, default `SPLIT_MIN`, on a machine with two cores or more)."""
    split_min = SPLIT_MIN if split_min is None else split_min
    if (os.cpu_count() or 1) < 2:
        return np.zeros(len(lengths), dtype=bool)
    return np.asarray(lengths) >= max(split_min, 2)


def _viterbi_split(le, log_p0, log_A, log_AT, idx, L, path) -> float:
    """One long sequence's Viterbi on two threads (see `viterbi_compiled`)."""
    m = L // 2
    K = le.shape[1]
    delta, beta = np.empty((m + 1, K)), np.empty((L - m, K))
    _in_threads((_kernel("_forward_py"), (le, log_p0, log_A, idx, m, delta)),
                (_kernel("_backward_py"), (le, log_AT, idx, m, L, beta)))
    total = delta[m] + beta[0]
    s = int(np.argmax(total))
    _in_threads((_kernel("_trace_back_py"), (delta, log_AT, idx, m, s, path)),
                (_kernel("_trace_forward_py"), (le, beta, log_A, idx, m, L, s, path)))
    return float(total[s])


def _in_threads(*calls) -> None:
    """Run compiled (GIL-free) calls at once, one thread each; the first on this one."""
    threads = [threading.Thread(target=fn, args=args) for fn, args in calls[1:]]
    for th in threads:
        th.start()
    fn, args = calls[0]
    fn(*args)
    for th in threads:
        th.join()
