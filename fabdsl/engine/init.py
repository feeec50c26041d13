"""The initial posterior q(0), made so that it does not depend on how the data are split.

Every random number that touches a step comes from a counter-based generator: a hash of
(restart key, sequence, step, state), the sequence counted across the whole data set. The
same restart therefore starts from the same q(0) whether the sequences sit in one array
or in shards on a cluster (`fabdsl.engine.backend`), and each piece below works on one
part of the data, with the global quantities (feature moments, the k-means subsample and
centres, the cluster-to-state scores) combined from the parts' sums.
"""

from __future__ import annotations

import numpy as np

SUBSAMPLE = 5000  # steps the k-means centres are found on
SPREAD_SHARE = 0.99  # the cluster indicator's share of q(0) in a "spread" start

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(z: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    return _mix_into(np.array(z, dtype=np.uint64))


def _mix_into(z: np.ndarray) -> np.ndarray:
    """`_mix` in place on a uint64 array of its own (one temporary, not five: the
    (n, T, K) draws of a long data set)."""
    t = np.empty_like(z)
    z += _GOLDEN
    for shift, factor in ((30, _M1), (27, _M2)):
        np.right_shift(z, np.uint64(shift), out=t)
        z ^= t
        z *= factor
    np.right_shift(z, np.uint64(31), out=t)
    z ^= t
    return z


def sub_key(key: int, stream: int) -> int:
    """An independent key for one use of a restart's key."""
    return int(_mix(np.array([key ^ stream], dtype=np.uint64))[0])


def step_hashes(key: int, first_sequence: int, n: int, T: int) -> np.ndarray:
    """(n, T) uint64 hash of each (global sequence, step) under `key`."""
    seq = np.arange(first_sequence, first_sequence + n, dtype=np.uint64)
    h = _mix(np.uint64(key) ^ seq)
    return _mix(h[:, None] ^ np.arange(T, dtype=np.uint64)[None, :])


def dirichlet_noise(key: int, first_sequence: int, n: int, T: int, K: int) -> np.ndarray:
    """(n, T, K) rows drawn from Dirichlet(1, ..., 1): normalised standard exponentials."""
    h = _mix_into(step_hashes(key, first_sequence, n, T)[..., None]
                  ^ np.arange(K, dtype=np.uint64))
    h >>= np.uint64(11)
    e = h.astype(np.float64)
    del h
    e += 0.5
    e *= 2.0**-53  # u in (0, 1)
    np.log(e, out=e)
    np.negative(e, out=e)
    e /= e.sum(axis=-1, keepdims=True)
    return e


def step_features(problem) -> np.ndarray:
    """(steps, d) the observations (every stream) and action of every step inside its
    sequence."""
    data = problem.data
    feats = [data.observations] + list(getattr(data, "streams", {}).values()) + \
        ([data.actions] if data.actions is not None else [])
    return np.concatenate([np.nan_to_num(f) for f in feats], axis=-1)[problem.mask]


def feature_sums(problem) -> tuple[int, np.ndarray]:
    X = step_features(problem)
    return len(X), X.sum(axis=0)


def feature_spread(problem, mean: np.ndarray) -> np.ndarray:
    X = step_features(problem)
    return ((X - mean) ** 2).sum(axis=0)


def feature_mean(counts: list[int], sums: list[np.ndarray]) -> np.ndarray:
    """Mean of the step features from the parts' `feature_sums`."""
    return sum(sums) / max(sum(counts), 1)


def feature_sd(counts: list[int], spreads: list[np.ndarray]) -> np.ndarray:
    """Standard deviation (1 where constant) from the parts' `feature_spread`."""
    sd = np.sqrt(sum(spreads) / max(sum(counts), 1))
    return np.where(sd > 0, sd, 1.0)


def subsample(problem, key: int, first_sequence: int, m: int = SUBSAMPLE):
    """The steps of this part with the m smallest hashes: (hashes, features).

    The m smallest over all parts are then the m smallest of the parts' candidates, so
    the subsample is the same however the data are split."""
    n, T = problem.mask.shape
    h = step_hashes(key, first_sequence, n, T)[problem.mask]
    X = step_features(problem)
    if len(h) > m:
        pick = np.argpartition(h, m - 1)[:m]
        h, X = h[pick], X[pick]
    return h, X


def merge_subsamples(parts, m: int = SUBSAMPLE) -> np.ndarray:
    """The global subsample, ordered by hash, from each part's candidates."""
    h = np.concatenate([p[0] for p in parts])
    X = np.concatenate([p[1] for p in parts])
    order = np.argsort(h, kind="stable")[:m]
    return X[order]


def kmeans(X: np.ndarray, K: int, rng: np.random.Generator, iters: int = 10) -> np.ndarray:
    """k-means++ seeding and a few Lloyd steps; (K, d) centres."""
    centres = [X[rng.integers(len(X))]]
    for _ in range(1, K):
        d2 = np.min(((X[:, None, :] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        prob = d2 / d2.sum() if d2.sum() > 0 else np.full(len(X), 1.0 / len(X))
        centres.append(X[rng.choice(len(X), p=prob)])
    C = np.array(centres)
    for _ in range(iters):
        lab = nearest(X, C)
        for k in range(K):
            if np.any(lab == k):
                C[k] = X[lab == k].mean(axis=0)
    return C


def nearest(X: np.ndarray, centres: np.ndarray, chunk: int = 2**18) -> np.ndarray:
    """Index of the nearest centre of each row, in chunks (no (N, K, d) array at once)."""
    out = np.empty(len(X), dtype=np.int64)
    for i in range(0, len(X), chunk):
        block = X[i : i + chunk]
        out[i : i + chunk] = ((block[:, None, :] - centres[None]) ** 2).sum(-1).argmin(axis=1)
    return out


def _hard(problem, mean, sd, centres) -> np.ndarray:
    X = (step_features(problem) - mean) / sd
    hard = np.zeros((len(X), len(centres)))
    hard[np.arange(len(X)), nearest(X, centres)] = 1.0
    return hard


def known_families(problem) -> list:
    """Emissions with nothing to estimate (``N(o; s, 1)``): their state values mean
    something, and clusters are matched to states through them."""
    return [e for e in problem.emissions if e.n_free() == 0]


def match_scores(problem, states, mean, sd, centres) -> np.ndarray:
    """(clusters, K) log-likelihood of each cluster's steps under each state (a sum)."""
    values = problem.values[states]
    loglik = sum(e.log_density({}, values)[problem.mask] for e in known_families(problem))
    return _hard(problem, mean, sd, centres).T @ loglik


def cluster_order(problem, states, centres, scores: np.ndarray | None) -> np.ndarray:
    """Column order that gives each state a cluster.

    With a known family, clusters go to the states under which their steps are most
    likely (an optimal assignment of the summed `scores`). Without one the values are
    labels, and clusters follow the first feature's order.
    """
    values = problem.values[states]
    if scores is None:
        return np.argsort(centres[:, 0])[np.argsort(np.argsort(values))]
    from scipy.optimize import linear_sum_assignment  # 0.3 s to import: only here

    clusters, assigned = linear_sum_assignment(-scores)
    order = np.empty(len(values), dtype=int)
    order[assigned] = clusters
    return order


def posterior(problem, K: int, key: int, first_sequence: int, clusters=None) -> np.ndarray:
    """q(0) of this part: Dirichlet rows, or 0.8 k-means one-hot + 0.2 Dirichlet noise.

    `clusters` is (mean, sd, centres, order[, share]) for a k-means start (share: of the
    cluster indicator, default 0.8), None for a random one.
    """
    n, T = problem.mask.shape
    noise = dirichlet_noise(sub_key(key, 2), first_sequence, n, T, K)
    if clusters is None:
        return noise * problem.mask[..., None]
    mean, sd, centres, order, *share = clusters
    hard = share[0] if share else 0.8  # the cluster indicator's share; the rest is noise
    q = np.zeros((n, T, K))
    q[problem.mask] = (hard * _hard(problem, mean, sd, centres)[:, order]
                       + (1 - hard) * noise[problem.mask])
    return q


def initial_posterior(problem, states, rng: np.random.Generator, method: str) -> np.ndarray:
    """q(0) on data held in one piece; `fabdsl.engine.backend` runs the same steps on
    parts and gets the same q(0)."""
    K = len(states)
    key = int(rng.integers(2**63))
    if method == "random" or K == 1:
        return posterior(problem, K, key, 0)
    n, total = feature_sums(problem)
    mean = feature_mean([n], [total])
    sd = feature_sd([n], [feature_spread(problem, mean)])
    X = (merge_subsamples([subsample(problem, sub_key(key, 1), 0)]) - mean) / sd
    centres = kmeans(X, K, rng)
    scores = (match_scores(problem, states, mean, sd, centres) if known_families(problem)
              else None)
    order = cluster_order(problem, states, centres, scores)
    return posterior(problem, K, key, 0, (mean, sd, centres, order))


def spread_start(problem, states, q: np.ndarray | None, params: dict) -> dict:
    """The ``spread`` start's dynamics: the transition's first M-step from the pairs of
    q(0) (q[t-1] q[t]^T, as if the steps were independent given their clusters), and the
    initial distribution at its own start rather than fitted to the first steps.

    The usual start leaves the transitions uniform, and a learned initial distribution
    fitted to one sequence's first step is one-hot: measured on the earthquake counts
    (docs/real-data.md), EM then reached the best K = 4 likelihood from none of 40 k-means
    starts, and from about one in seven of these. `q` is None for data in shards, which
    then keep the usual start.
    """
    if q is None:
        return params
    K = len(states)
    values = problem.values[states]
    mask = problem.mask
    stats = problem.transition.new_stats(K)
    T = q.shape[1]
    step = max(1, 2**22 // max(1, q.shape[0] * K * K))  # bounded (n, steps, K, K) blocks
    for t0 in range(1, T, step):
        t1 = min(T, t0 + step)
        xi = q[:, t0 - 1 : t1 - 1, :, None] * q[:, t0:t1, None, :]
        problem.transition.accumulate(stats, t0, t1, xi * mask[:, t0:t1, None, None])
    out = dict(params)
    # one pseudo-count per from-state, spread evenly: no transition starts at zero
    out["transition"] = problem.transition.mstep(stats + 1.0 / K, values)
    out["initial"] = problem.initial.init_params(K, states)
    couple = getattr(problem.initial, "couple", None)
    if couple is not None:  # p0 made from the transition (fd.Stationary)
        out["transition"], out["initial"] = couple(None, None, None, out["transition"])
    return out
