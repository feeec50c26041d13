"""The E-step posterior and the exact wFIC against brute force over all state paths.

Everything on the reference side is written from the spec (§1-§4) and scipy densities:
the complete-data log-likelihood p*, the FAB tilt, the weights, the occupancies N_k,
N^dep_k, W_k and the free-parameter counts D. Only the data, the parameters and the
estep's returned entropy and transition statistics are passed from fabdsl to fabdsl.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import norm

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.io.data import dataset_from_arrays

DISCOUNT = 0.8
LENGTHS = np.array([4, 1, 3])
T = 4


def reward_fn(v, a):
    """The paper's reward (spec §6)."""
    return (-v**2 - a**2 + 10) / 10


def build(kind: str, K: int):
    """A tiny model and data set.

    kind: ``nearest`` (NearestRank on s + a, uniform p0, Normal policy), ``tabular``
    (Tabular, learned p0, Normal policy) or ``by_action`` (Tabular(by_action=True), learned
    p0, Categorical policy on Discrete(2)).
    """
    m = fd.Model("tiny", states=fd.States(max=K), discount=DISCOUNT)
    s = m.state
    discrete = kind == "by_action"
    a = m.action(fd.Discrete(2) if discrete else fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=s, scale=fd.free(fd.positive)))
    if discrete:
        m.act(a, fd.Categorical())
    else:
        m.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    if kind == "nearest":
        m.transition(fd.NearestRank(target=s + a))
    else:
        m.transition(fd.Tabular(by_action=discrete))
        m.initial(fd.Learned())
    m.reward((-s**2 - a**2 + 10) / 10)
    cm = compile_model(m)
    rng = np.random.default_rng(42)
    n = len(LENGTHS)
    obs = rng.normal(loc=rng.integers(1, K + 1, size=(n, T)), scale=1.0)
    if discrete:
        act = rng.integers(0, 2, size=(n, T))
    else:
        act = rng.normal(loc=0.8, scale=1.0, size=(n, T))
    data = dataset_from_arrays(cm, {"observations": obs, "actions": act, "lengths": LENGTHS})
    return cm, data, obs, act


def random_params(kind, K, rng):
    """Parameters in the engine's layout, drawn at random."""
    obs = {"scale": rng.uniform(0.6, 1.6, size=(K, 1))}
    if kind == "by_action":
        probs = rng.dirichlet(np.ones(2), size=K)
        pol = {"probs": probs}
        trans = {"probs": rng.dirichlet(np.ones(K), size=(2, K))}
    else:
        pol = {"loc": rng.normal(size=(K, 1)), "scale": rng.uniform(0.5, 2.0, size=(K, 1))}
        if kind == "nearest":
            trans = {"probs": rng.dirichlet(np.ones(K))}
        else:
            trans = {"probs": rng.dirichlet(np.ones(K), size=(1, K))}
    if kind == "nearest":
        initial = {"probs": np.full(K, 1.0 / K)}
    else:
        initial = {"probs": rng.dirichlet(np.ones(K))}
    return {"emissions": [obs, pol], "transition": trans, "initial": initial}


# ---- the reference, from the spec -------------------------------------------------------
def counts(kind, K):
    """Free-parameter counts of the tiny models (spec §1, §3).

    Returns (D_eta, D_lambda per from-state, D_theta, global groups [(D, N)]).
    """
    D_eta = 1  # free observation scale
    D_theta = 1 if kind == "by_action" else 2  # Categorical(2): 1; Normal: loc + scale
    if kind == "nearest":
        return D_eta, 0, D_theta, [(K - 1, float(np.sum(LENGTHS - 1)))]
    D_lam = (K - 1) * (2 if kind == "by_action" else 1)
    return D_eta, D_lam, D_theta, [(K - 1, float(len(LENGTHS)))]


def nearest_rank_matrix(values, actions_prev):
    """P[k', k] = rank of state k by distance to v_{k'} + a (ties: smaller value first)."""
    K = len(values)
    R = np.zeros((K, K), dtype=int)
    for kp in range(K):
        target = values[kp] + actions_prev
        order = sorted(range(K), key=lambda k: (abs(values[k] - target), values[k]))
        for r, k in enumerate(order):
            R[kp, k] = r
    return R


def transition_matrix(kind, params, values, a_prev):
    probs = params["transition"]["probs"]
    if kind == "nearest":
        return probs[nearest_rank_matrix(values, a_prev)]
    if kind == "by_action":
        return probs[int(a_prev)]
    return probs[0]


def log_terms(kind, params, values, o, a):
    """Per step log p_o(o_t|k) and log pi(a_t|k), each (L, K)."""
    obs, pol = params["emissions"]
    lo = norm.logpdf(o[:, None], loc=values[None, :], scale=obs["scale"][:, 0][None, :])
    if kind == "by_action":
        lp = np.log(pol["probs"][:, a.astype(int)].T)
    else:
        lp = norm.logpdf(a[:, None], loc=pol["loc"][:, 0][None, :],
                         scale=pol["scale"][:, 0][None, :])
    return lo, lp


def spec_weights(criterion, values, q, act, mask):
    """Spec §2: expected reward under q, reward-to-go, shift, mean normalisation."""
    if criterion != "wfic":
        return mask.astype(float)
    n, T_ = mask.shape
    r = np.zeros((n, T_))
    for i in range(n):
        for t in range(int(LENGTHS[i])):
            r[i, t] = np.sum(q[i, t] * reward_fn(values, act[i, t]))
    Q = np.zeros((n, T_))
    for i in range(n):
        L = int(LENGTHS[i])
        for t in range(L):
            Q[i, t] = sum(DISCOUNT ** (j - t) * r[i, j] for j in range(t, L))
    w = np.where(mask, Q - Q[mask].min(), 0.0)
    return w / w[mask].mean()


def occupancies(q, w):
    """(N_k, N^dep_k, W_k) of spec §3 from per-step marginals."""
    N = q.sum(axis=(0, 1))
    dep = np.arange(T)[None, :] < (LENGTHS - 1)[:, None]
    Ndep = np.einsum("nt,ntk->k", dep.astype(float), q)
    W = np.einsum("nt,ntk->k", w, q)
    return N, Ndep, W


def block_log(N):
    """A per-state block's log count: log N, and 0 below one step, where no penalty may
    turn into a bonus (docs/algorithm.md, the support floor)."""
    return np.log(np.maximum(N, 1.0))


def block_slope(D, N):
    """The slope of (D / 2) block_log(N): D / (2 N), 0 below one step."""
    return np.where(N >= 1.0, D / (2 * np.maximum(N, 1.0)), 0.0)


def brute_force(kind, criterion, values, obs, act, w, tilt_params, eval_params, q_prev):
    """Path posterior of the FAB-tilted chain at `tilt_params` and the exact criterion
    E_P[log p*] + H(P) - penalties at `eval_params`.

    Returns (q marginals, log Z of the tilted chain, criterion).
    """
    K = len(values)
    n = len(LENGTHS)
    D_eta, D_lam, D_theta, groups = counts(kind, K)
    penalised = criterion != "ml"
    if penalised:
        N0, Ndep0, W0 = occupancies(q_prev, w)
    q = np.zeros((n, T, K))
    expected, entropy, log_z_total = 0.0, 0.0, 0.0
    for i in range(n):
        L = int(LENGTHS[i])
        o, a = obs[i, :L], act[i, :L]
        lo_t, lp_t = log_terms(kind, tilt_params, values, o, a)
        lo_e, lp_e = log_terms(kind, eval_params, values, o, a)
        log_delta = np.zeros((L, K))
        if penalised:
            for t in range(L):
                log_delta[t] = (-block_slope(D_eta, N0) - (t < L - 1) * block_slope(D_lam, Ndep0)
                                - w[i, t] * block_slope(D_theta, W0))
        A_t = [None] + [transition_matrix(kind, tilt_params, values, a[t - 1]) for t in range(1, L)]
        A_e = [None] + [transition_matrix(kind, eval_params, values, a[t - 1]) for t in range(1, L)]
        p0_t = np.log(tilt_params["initial"]["probs"])
        p0_e = np.log(eval_params["initial"]["probs"])
        paths = list(itertools.product(range(K), repeat=L))
        log_tilted = np.empty(len(paths))
        log_star = np.empty(len(paths))
        for p, S in enumerate(paths):
            lt = p0_t[S[0]]
            ls = p0_e[S[0]]
            for t in range(L):
                lt += lo_t[t, S[t]] + w[i, t] * lp_t[t, S[t]] + log_delta[t, S[t]]
                ls += lo_e[t, S[t]] + w[i, t] * lp_e[t, S[t]]
                if t >= 1:
                    lt += np.log(A_t[t][S[t - 1], S[t]])
                    ls += np.log(A_e[t][S[t - 1], S[t]])
            log_tilted[p] = lt
            log_star[p] = ls
        lz = logsumexp(log_tilted)
        log_z_total += lz
        P = np.exp(log_tilted - lz)
        expected += float(np.sum(P * log_star))
        entropy -= float(np.sum(P * (log_tilted - lz)))
        for p, S in enumerate(paths):
            for t in range(L):
                q[i, t, S[t]] += P[p]
    value = expected + entropy
    if penalised:
        N, Ndep, W = occupancies(q, w)
        value -= np.sum(0.5 * D_eta * block_log(N))
        if D_lam:
            value -= np.sum(0.5 * D_lam * block_log(Ndep))
        value -= np.sum(0.5 * D_theta * block_log(W))
        value -= sum(0.5 * D * np.log(Ng) for D, Ng in groups)
    return q, log_z_total, value


CONFIGS = [
    ("nearest", 3, "wfic", [0, 1, 2]),
    ("nearest", 3, "fic", [0, 1, 2]),
    ("nearest", 3, "ml", [0, 1, 2]),
    ("nearest", 3, "wfic", [0, 2]),  # a pruned state set: survivors keep their values
    ("tabular", 3, "wfic", [0, 1, 2]),
    ("tabular", 3, "fic", [0, 1, 2]),
    ("tabular", 3, "wfic", [1, 2]),
    ("by_action", 2, "wfic", [0, 1]),
    ("by_action", 2, "fic", [0, 1]),
]


@pytest.mark.parametrize("case", range(len(CONFIGS)))
def test_estep_and_criterion_match_enumeration(case):
    """engine.estep's q and log Z, and engine.criterion, equal brute-force enumeration."""
    kind, K_max, criterion, states = CONFIGS[case]
    cm, data, obs, act = build(kind, K_max)
    bm = cm.bind(data)
    engine = Engine(bm, FitOptions(criterion=criterion))
    states = np.array(states)
    K = len(states)
    values = cm.values[states]
    rng = np.random.default_rng(100 + case)
    mask = data.mask
    q_prev = rng.dirichlet(np.ones(K), size=(len(LENGTHS), T)) * mask[..., None]
    post_prev = engine.posterior(q_prev)

    w = engine.weights(states, post_prev)
    w_ref = spec_weights(criterion, values, q_prev, act, mask)
    np.testing.assert_allclose(w.parts[0], w_ref, rtol=1e-12, atol=1e-12)

    # the D's the engine penalises with are the spec's counts
    D_eta, D_lam, D_theta, groups = counts(kind, K)
    dims = engine.penalty_dims(K)
    if criterion == "ml":
        assert dims == [] and engine.global_penalty(K) == 0.0
    else:
        got = dict(dims)
        np.testing.assert_array_equal(got["observation"], np.full(K, D_eta))
        np.testing.assert_array_equal(got["action"], np.full(K, D_theta))
        np.testing.assert_array_equal(got.get("transition", np.zeros(K)), np.full(K, D_lam))
        assert engine.global_penalty(K) == pytest.approx(
            sum(0.5 * D * np.log(N) for D, N in groups), rel=1e-14)

    params = random_params(kind, K, rng)
    logs = engine.emission_logs(states, params)
    res = engine.estep(states, params, logs, w, post_prev, criterion != "ml")
    q, stats, H, log_z = res.q, res.trans_stats, res.entropy, res.log_z
    q_bf, log_z_bf, value_bf = brute_force(kind, criterion, values, obs, act, w.parts[0],
                                           params, params, q_prev)
    np.testing.assert_allclose(engine.posterior_array(q), q_bf, rtol=0, atol=1e-10)
    assert log_z == pytest.approx(log_z_bf, rel=1e-10, abs=1e-10)
    value = engine.criterion(states, q, w, H, stats, params, logs)
    assert value == pytest.approx(value_bf, rel=1e-10, abs=1e-10)

    # the criterion at other parameters (those of the next M-step), same posterior
    new = engine.mstep(states, q, w, stats, params, res)
    new_logs = engine.emission_logs(states, new)
    value_new = engine.criterion(states, q, w, H, stats, new, new_logs)
    *_, value_new_bf = brute_force(kind, criterion, values, obs, act, w.parts[0], params, new,
                                   q_prev)
    assert value_new == pytest.approx(value_new_bf, rel=1e-10, abs=1e-10)
    # the M-step maximises E_q[log p*], so the criterion cannot drop at fixed q
    assert value_new >= value - 1e-9 * abs(value)


@pytest.mark.parametrize("kind", ["nearest", "tabular"])
def test_criterion_of_untilted_posterior(kind):
    """The criterion is exact for any chain posterior, here the untilted one (no FAB factor):
    E_q[log p*] + H(q) by enumeration minus the spec penalties at that q."""
    cm, data, obs, act = build(kind, 3)
    engine = Engine(cm.bind(data), FitOptions(criterion="fic"))
    states = np.arange(3)
    rng = np.random.default_rng(9)
    params = random_params(kind, 3, rng)
    w = engine.weights(states, None)
    logs = engine.emission_logs(states, params)
    res = engine.estep(states, params, logs, w, None, penalise=False)
    value = engine.criterion(states, res.q, w, res.entropy, res.trans_stats, params, logs)
    q_bf, _, value_ml = brute_force(kind, "ml", cm.values, obs, act, w.parts[0], params, params,
                                    None)
    np.testing.assert_allclose(engine.posterior_array(res.q), q_bf, rtol=0, atol=1e-10)
    D_eta, D_lam, D_theta, groups = counts(kind, 3)
    N, Ndep, W = occupancies(q_bf, w.parts[0])
    pen = (np.sum(0.5 * D_eta * block_log(N)) + np.sum(0.5 * D_lam * block_log(Ndep))
           + np.sum(0.5 * D_theta * block_log(W)) + sum(0.5 * D * np.log(g) for D, g in groups))
    assert value == pytest.approx(value_ml - pen, rel=1e-10)


@pytest.mark.parametrize("discount", [0.0, 0.5, 0.9])
def test_recorded_reward_weights(discount):
    """Spec §2 with recorded rewards: reward-to-go, shift by the minimum, mean 1."""
    m = fd.Model("rec", states=fd.States(max=2), discount=discount)
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, fd.Normal())
    m.reward("recorded")
    cm = compile_model(m)
    rng = np.random.default_rng(17)
    n = len(LENGTHS)
    rewards = rng.normal(size=(n, T))
    data = dataset_from_arrays(cm, {"observations": rng.normal(size=(n, T)),
                                    "actions": rng.normal(size=(n, T)),
                                    "rewards": rewards, "lengths": LENGTHS})
    engine = Engine(cm.bind(data), FitOptions(criterion="wfic"))
    mask = data.mask
    Q = np.zeros((n, T))
    for i in range(n):
        for t in range(int(LENGTHS[i])):
            Q[i, t] = sum(discount ** (j - t) * rewards[i, j] for j in range(t, int(LENGTHS[i])))
    ref = np.where(mask, Q - Q[mask].min(), 0.0)
    ref /= ref[mask].mean()
    q = rng.dirichlet(np.ones(2), size=(n, T)) * mask[..., None]
    w = engine.weights(np.arange(2), engine.posterior(q)).parts[0]
    np.testing.assert_allclose(w, ref, rtol=1e-12, atol=1e-12)
    assert np.all(w[mask] >= 0)
