"""Posterior inference with given parameters (fabdsl.inference): filter, smoother, Viterbi,
per-sequence scores, against brute-force enumeration and hmmlearn, on long sequences, and
numpy against the compiled kernels."""

from __future__ import annotations

import itertools
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

import fabdsl as fd
from fabdsl.engine import decoding as kern
from fabdsl.inference import Decoder


def gaussian_model(max_states=4):
    model = fd.Model("test-gaussian-hmm", states=fd.States(max=max_states))
    o = model.observation(fd.Real())
    model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    model.transition(fd.Tabular())
    model.initial(fd.Learned())
    return model


def categorical_model(n_symbols, max_states=4):
    model = fd.Model("test-categorical-hmm", states=fd.States(max=max_states))
    o = model.observation(fd.Discrete(n_symbols))
    model.observe(o, fd.Categorical())
    model.transition(fd.Tabular())
    model.initial(fd.Learned())
    return model


def action_model():
    """Discrete actions that drive the transition (Tabular by action) and a Categorical
    policy: the policy term and the action-indexed matrices both enter the chain."""
    model = fd.Model("test-actions", states=fd.States(max=3))
    a = model.action(fd.Discrete(2))
    o = model.observation(fd.Real())
    model.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    model.act(a, fd.Categorical())
    model.transition(fd.Tabular(by_action=True))
    model.initial(fd.Learned())
    return model


def random_simplex(rng, *shape):
    x = rng.gamma(1.0, size=shape)
    return x / x.sum(axis=-1, keepdims=True)


def gaussian_params(rng, K):
    return {"states": [{"value": k + 1, "observation": {"loc": float(rng.normal(0, 2)),
                                                        "scale": float(rng.uniform(0.5, 2))}}
                       for k in range(K)],
            "transition": {"probs": random_simplex(rng, K, K).tolist()},
            "initial": {"probs": random_simplex(rng, K).tolist()}}


def categorical_params(rng, K, n_symbols):
    return {"states": [{"value": k + 1,
                        "observation": {"probs": random_simplex(rng, n_symbols).tolist()}}
                       for k in range(K)],
            "transition": {"probs": random_simplex(rng, K, K).tolist()},
            "initial": {"probs": random_simplex(rng, K).tolist()}}


# ---- brute force ----------------------------------------------------------------------------

def enumerate_paths(log_joint, K, L):
    """All K^L paths of one sequence with their log joint probabilities."""
    paths = np.array(list(itertools.product(range(K), repeat=L)))
    return paths, np.array([log_joint(p) for p in paths])


def brute_force(log_joint_of, K, L):
    """filtered (L, K), smoothed (L, K), MAP path, its log joint, log-likelihood, from
    enumerating every path (and every prefix, for the filter)."""
    paths, lj = enumerate_paths(lambda p: log_joint_of(p, len(p)), K, L)
    log_lik = np.logaddexp.reduce(lj)
    smoothed = np.zeros((L, K))
    for t in range(L):
        for k in range(K):
            smoothed[t, k] = np.exp(np.logaddexp.reduce(lj[paths[:, t] == k]) - log_lik)
    filtered = np.zeros((L, K))
    for t in range(L):
        prefixes, plj = enumerate_paths(lambda p: log_joint_of(p, len(p)), K, t + 1)
        total = np.logaddexp.reduce(plj)
        for k in range(K):
            filtered[t, k] = np.exp(np.logaddexp.reduce(plj[prefixes[:, t] == k]) - total)
    best = int(np.argmax(lj))
    return filtered, smoothed, paths[best], lj[best], log_lik


def check_against_brute_force(decoder, data, log_joint_for):
    out = decoder.decode(data)
    n, T = data["observations"].shape[:2]
    lengths = data.get("lengths", np.full(n, T))
    K = decoder.n_states
    worst = 0.0
    for i in range(n):
        L = int(lengths[i])
        filt, smooth, path, lp, ll = brute_force(log_joint_for(i), K, L)
        worst = max(worst, np.abs(out.filtered[i, :L] - filt).max(),
                    np.abs(out.smoothed[i, :L] - smooth).max())
        np.testing.assert_allclose(out.filtered[i, :L], filt, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.smoothed[i, :L], smooth, rtol=0, atol=1e-12)
        assert np.all(out.filtered[i, L:] == 0) and np.all(out.smoothed[i, L:] == 0)
        np.testing.assert_array_equal(out.map_states[i, :L], path)
        assert np.all(out.map_states[i, L:] == -1)
        assert out.map_log_prob[i] == pytest.approx(lp, rel=1e-12, abs=1e-12)
        assert out.log_likelihood[i] == pytest.approx(ll, rel=1e-12, abs=1e-12)
    return worst


def test_brute_force_without_actions_with_missing_observations():
    rng = np.random.default_rng(3)
    K = 3
    params = gaussian_params(rng, K)
    decoder = Decoder(gaussian_model(), params)
    obs = rng.normal(0, 2, size=(4, 6))
    obs[0, 2] = np.nan  # a missing observation contributes 1 to the emission
    obs[2, 0] = np.nan
    lengths = np.array([6, 4, 5, 1])
    data = {"observations": obs, "lengths": lengths}
    loc = np.array([s["observation"]["loc"] for s in params["states"]])
    scale = np.array([s["observation"]["scale"] for s in params["states"]])
    A = np.array(params["transition"]["probs"])
    p0 = np.array(params["initial"]["probs"])

    def log_joint_for(i):
        def log_joint(p, L):
            total = np.log(p0[p[0]])
            for t in range(L):
                if t > 0:
                    total += np.log(A[p[t - 1], p[t]])
                if not np.isnan(obs[i, t]):
                    total += stats.norm.logpdf(obs[i, t], loc[p[t]], scale[p[t]])
            return total
        return log_joint

    check_against_brute_force(decoder, data, log_joint_for)


def test_brute_force_with_actions():
    rng = np.random.default_rng(4)
    K = 3
    A = random_simplex(rng, 2, K, K)
    pi = random_simplex(rng, K, 2)
    p0 = random_simplex(rng, K)
    loc, scale = rng.normal(0, 1.5, K), rng.uniform(0.5, 1.5, K)
    params = {"states": [{"value": k + 1, "observation": {"loc": loc[k], "scale": scale[k]},
                          "policy": {"probs": pi[k].tolist()}} for k in range(K)],
              "transition": {"by_action": True, "probs": A.tolist()},
              "initial": {"probs": p0.tolist()}}
    decoder = Decoder(action_model(), params)
    obs = rng.normal(0, 1.5, size=(3, 5))
    act = rng.integers(0, 2, size=(3, 5))
    lengths = np.array([5, 3, 2])
    data = {"observations": obs, "actions": act, "lengths": lengths}

    def log_joint_for(i):
        def log_joint(p, L):
            total = np.log(p0[p[0]])
            for t in range(L):
                if t > 0:  # the action taken at t - 1 chooses the matrix into t
                    total += np.log(A[act[i, t - 1], p[t - 1], p[t]])
                total += stats.norm.logpdf(obs[i, t], loc[p[t]], scale[p[t]])
                total += np.log(pi[p[t], act[i, t]])
            return total
        return log_joint

    check_against_brute_force(decoder, data, log_joint_for)


def test_scores_sum_to_the_fit_log_likelihood():
    """score_samples sums to FitResult.log_likelihood, the engine's E-step normaliser."""
    model = fd.load_model("models/paper_synthetic.py")
    sim = fd.simulate(model, "examples/paper_synthetic.truth.json", n=6, T=20, seed=2)
    result = fd.fit(model, sim, restarts=1, max_iter=30)
    scores = result.score_samples(sim)
    assert scores.shape == (6,)
    assert scores.sum() == pytest.approx(result.log_likelihood(sim), rel=1e-12)


# ---- hmmlearn -------------------------------------------------------------------------------

def variable_sequences(rng, n, low, high):
    lengths = rng.integers(low, high, size=n)
    return lengths, int(lengths.max())


def padded(flat, lengths):
    T = int(lengths.max())
    out = np.full((len(lengths), T), np.nan)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    for i, (s, L) in enumerate(zip(starts, lengths, strict=True)):
        out[i, :L] = flat[s : s + L]
    return out


def unpadded(arr, lengths):
    return np.concatenate([arr[i, :L] for i, L in enumerate(lengths)])


def compare_with_hmmlearn(hmm, decoder, data, flat, lengths):
    out = decoder.decode(data)
    X = flat.reshape(-1, 1)
    post = hmm.predict_proba(X, lengths)
    logprob, states = hmm.decode(X, lengths, algorithm="viterbi")
    total, post2 = hmm.score_samples(X, lengths)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    per_seq = np.array([hmm.score(X[s : s + L]) for s, L in zip(starts, lengths, strict=True)])
    diffs = {
        "smoothed": np.abs(unpadded(out.smoothed, lengths) - post).max(),
        "log_likelihood": np.abs(out.log_likelihood - per_seq).max(),
        "map_log_prob": abs(out.map_log_prob.sum() - logprob),
    }
    np.testing.assert_allclose(unpadded(out.smoothed, lengths), post, rtol=0, atol=1e-10)
    np.testing.assert_allclose(post2, post, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.log_likelihood, per_seq, rtol=1e-10, atol=1e-10)
    assert out.log_likelihood.sum() == pytest.approx(total, rel=1e-10)
    assert out.map_log_prob.sum() == pytest.approx(logprob, rel=1e-10)
    np.testing.assert_array_equal(unpadded(out.map_states, lengths), states)
    # filtered: hmmlearn has no filter; the last step's filter is the last step's smoother
    last = lengths - 1
    np.testing.assert_allclose(out.filtered[np.arange(len(lengths)), last],
                               out.smoothed[np.arange(len(lengths)), last], atol=1e-12)
    return diffs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gaussian_hmm_matches_hmmlearn(seed):
    hmmlearn = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(seed)
    K = 4
    params = gaussian_params(rng, K)
    hmm = hmmlearn.GaussianHMM(n_components=K, covariance_type="diag", init_params="",
                               params="")
    hmm.startprob_ = np.array(params["initial"]["probs"])
    hmm.transmat_ = np.array(params["transition"]["probs"])
    hmm.means_ = np.array([[s["observation"]["loc"]] for s in params["states"]])
    hmm.covars_ = np.array([[s["observation"]["scale"] ** 2] for s in params["states"]])
    lengths, _ = variable_sequences(rng, 7, 5, 60)
    flat, _ = hmm.sample(int(lengths.sum()), random_state=seed)
    flat = flat[:, 0]
    data = {"observations": padded(flat, lengths), "lengths": lengths}
    compare_with_hmmlearn(hmm, Decoder(gaussian_model(), params), data, flat, lengths)


@pytest.mark.parametrize("seed", [0, 1])
def test_categorical_hmm_matches_hmmlearn(seed):
    hmmlearn = pytest.importorskip("hmmlearn.hmm")
    rng = np.random.default_rng(10 + seed)
    K, n_symbols = 3, 5
    params = categorical_params(rng, K, n_symbols)
    hmm = hmmlearn.CategoricalHMM(n_components=K, n_features=n_symbols, init_params="",
                                  params="")
    hmm.startprob_ = np.array(params["initial"]["probs"])
    hmm.transmat_ = np.array(params["transition"]["probs"])
    hmm.emissionprob_ = np.array([s["observation"]["probs"] for s in params["states"]])
    lengths, _ = variable_sequences(rng, 6, 3, 50)
    flat = rng.integers(0, n_symbols, size=int(lengths.sum()))
    data = {"observations": padded(flat.astype(float), lengths), "lengths": lengths}
    compare_with_hmmlearn(hmm, Decoder(categorical_model(n_symbols), params), data, flat,
                          lengths)


# ---- long sequences ---------------------------------------------------------------------------

def test_a_million_steps_do_not_underflow():
    rng = np.random.default_rng(5)
    K = 2
    params = gaussian_params(rng, K)
    decoder = Decoder(gaussian_model(), params)
    T = 10**6
    obs = rng.normal(0, 2, size=(1, T))
    out = decoder.decode({"observations": obs})
    assert np.all(np.isfinite(out.filtered)) and np.all(np.isfinite(out.smoothed))
    np.testing.assert_allclose(out.filtered.sum(axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(out.smoothed.sum(axis=-1), 1.0, atol=1e-10)
    assert np.isfinite(out.log_likelihood[0]) and np.isfinite(out.map_log_prob[0])
    # the MAP path's joint is below the likelihood, and of the same order (it is a sum of
    # a million terms, none lost)
    assert out.map_log_prob[0] < out.log_likelihood[0] < 0
    assert out.log_likelihood[0] < -T * 0.5
    # the score is additive: the first half's score plus the second's, given the state
    # distribution where the first half ends, is the whole; here simply: two halves scored
    # as separate sequences differ from the whole by less than the information of a step
    halves = decoder.score_samples({"observations": obs.reshape(2, T // 2)})
    assert abs(halves.sum() - out.log_likelihood[0]) < 20


# ---- the numpy recursions against the compiled ones -------------------------------------------

@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), K=st.integers(1, 5), n=st.integers(1, 5),
       T=st.integers(1, 12), n_actions=st.integers(1, 3))
def test_numpy_and_compiled_recursions_agree(seed, K, n, T, n_actions):
    if not kern.numba_available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(seed)
    log_e = rng.normal(0, 3, size=(n, T, K))
    log_e[rng.random((n, T, K)) < 0.1] = -np.inf  # impossible states, not whole steps
    log_e[..., 0] = np.where(np.isinf(log_e).all(axis=-1), 0.0, log_e[..., 0])
    A = random_simplex(rng, n_actions, K, K)
    index = rng.integers(0, n_actions, size=(n, T)) if n_actions > 1 else None
    lengths = rng.integers(1, T + 1, size=n)
    log_p0 = np.log(random_simplex(rng, K))
    args = (log_e, log_p0, A, index, lengths)
    a1, z1 = kern.filter_numpy(*args)
    a2, z2 = kern.filter_compiled(*args)
    np.testing.assert_allclose(a1, a2, atol=1e-12)
    np.testing.assert_allclose(z1, z2, rtol=1e-12)
    p1, l1 = kern.viterbi_numpy(*args)
    p2, l2 = kern.viterbi_compiled(*args)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_allclose(l1, l2, rtol=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), K=st.integers(1, 3), T=st.integers(1, 5))
def test_viterbi_is_the_best_path(seed, K, T):
    """Property: no enumerated path has a higher joint than the Viterbi path's."""
    rng = np.random.default_rng(seed)
    log_e = rng.normal(0, 2, size=(1, T, K))
    A = random_simplex(rng, 1, K, K)
    log_p0 = np.log(random_simplex(rng, K))
    path, lp = kern.viterbi_numpy(log_e, log_p0, A, None, np.array([T]))

    def joint(p):
        return log_p0[p[0]] + sum(np.log(A[0, p[t - 1], p[t]]) for t in range(1, T)) \
            + sum(log_e[0, t, p[t]] for t in range(T))

    best = max(joint(p) for p in itertools.product(range(K), repeat=T))
    assert lp[0] == pytest.approx(best, rel=1e-12, abs=1e-12)
    assert joint(path[0]) == pytest.approx(lp[0], rel=1e-12, abs=1e-12)


# ---- the other entry points ---------------------------------------------------------------------

def test_fit_result_methods_and_parameter_file_agree():
    model = fd.load_model("models/paper_synthetic.py")
    sim = fd.simulate(model, "examples/paper_synthetic.truth.json", n=4, T=15, seed=1)
    truth = Decoder(model, "examples/paper_synthetic.truth.json")
    out = truth.decode(sim)
    assert out.filtered.shape == out.smoothed.shape == (4, 15, 3)
    np.testing.assert_array_equal(out.state_values, [1, 2, 3])
    result = fd.fit(model, sim, restarts=1, max_iter=20)
    dec = result.decode(sim)
    np.testing.assert_allclose(result.filter(sim), dec.filtered)
    np.testing.assert_allclose(result.smooth(sim), dec.smoothed)
    np.testing.assert_array_equal(result.viterbi(sim)[0], dec.map_states)
    # a result file decodes as its FitResult does
    same = Decoder(model, result.to_dict()).decode(sim)
    np.testing.assert_allclose(same.smoothed, dec.smoothed, atol=1e-12)


def test_predict_action_is_the_agents_belief_weighted_policy():
    model = fd.load_model("tests/models/discrete_actions.py")
    params = {"states": [{"value": v, "observation": {"loc": v}, "policy": {"probs": p}}
                         for v, p in ((1, [0.7, 0.2, 0.1]), (2, [0.1, 0.3, 0.6]))],
              "transition": {"probs": [[0.9, 0.1], [0.2, 0.8]]}}
    sim = fd.simulate(model, params, n=3, T=8, seed=0)
    forecast = Decoder(model, params).predict_action(sim)
    agents = fd.AgentBatch(model, params, n_agents=3)
    belief = agents.beliefs(sim["observations"], sim["actions"])
    np.testing.assert_allclose(forecast.belief, belief)
    pi = np.array([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6]])
    np.testing.assert_allclose(forecast.probs, belief @ pi, atol=1e-12)
    np.testing.assert_allclose(forecast.probs.sum(axis=-1), 1.0)
    np.testing.assert_allclose(np.exp(forecast.log_density(sim["actions"])),
                               np.take_along_axis(forecast.probs, sim["actions"][..., None],
                                                  axis=-1)[..., 0], atol=1e-12)


def test_predict_action_needs_an_action():
    params = gaussian_params(np.random.default_rng(0), 2)
    with pytest.raises(fd.FabdslError, match="declares no action"):
        Decoder(gaussian_model(), params).predict_action({"observations": np.zeros((1, 3))})


def test_sample_is_seeded_and_names_the_decoded_states():
    model = fd.load_model("models/paper_synthetic.py")
    truth = Decoder(model, "examples/paper_synthetic.truth.json")
    a, b = truth.sample(3, 10, seed=4), truth.sample(3, 10, seed=4)
    np.testing.assert_array_equal(a["observations"], b["observations"])
    assert a["states"].min() >= 0 and a["states"].max() < truth.n_states
    assert not np.array_equal(a["actions"], truth.sample(3, 10, seed=5)["actions"])
    with pytest.raises(fd.FabdslError, match="n must be an integer"):
        truth.sample(0, 10)


def test_inference_inputs_are_validated():
    params = gaussian_params(np.random.default_rng(0), 2)
    decoder = Decoder(gaussian_model(), params)
    with pytest.raises(fd.FabdslError, match="numpy array"):
        decoder.filter(np.zeros((2, 3)))
    with pytest.raises(fd.DataError, match="observations"):
        decoder.smooth({"obs": np.zeros((2, 3))})
    with pytest.raises(fd.FabdslError, match="needs parameters"):
        Decoder(gaussian_model())


def test_split_viterbi_of_a_long_sequence_is_the_serial_one():
    """The two-thread Viterbi of a long sequence (forward over one half, backward over the
    other) gives the serial kernel's path and log-probability, and numpy's."""
    if not kern.numba_available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(8)
    K, T = 4, 5000
    log_e = rng.normal(0, 2, size=(2, T, K))
    A = random_simplex(rng, 2, K, K)
    index = rng.integers(0, 2, size=(2, T))
    lengths = np.array([T, 3001])
    log_p0 = np.log(random_simplex(rng, K))
    args = (log_e, log_p0, A, index, lengths)
    split = kern.viterbi_compiled(*args, split_min=1000)
    serial = kern.viterbi_compiled(*args, split_min=10**9)
    reference = kern.viterbi_numpy(*args)
    for other in (serial, reference):
        np.testing.assert_array_equal(split[0], other[0])
        np.testing.assert_allclose(split[1], other[1], rtol=1e-12)


def test_an_error_in_a_split_thread_is_raised_not_lost():
    """The two-thread split runs one call on another thread: what fails there reaches the
    caller (a lost exception would leave the half path unwritten)."""
    done = []

    def fails():
        raise ValueError("in the other thread")

    with pytest.raises(ValueError, match="in the other thread"):
        kern._in_threads((lambda: done.append(1), ()), (fails, ()))
    assert done == [1]  # the calling thread's call ran to the end


def test_log_likelihood_and_score_refuse_a_numpy_array():
    model = fd.load_model("models/gaussian_hmm.py")
    sim = fd.simulate(model, "examples/gaussian_hmm.truth.json", n=4, T=10, seed=0)
    result = fd.fit(model, sim, criterion="fic", restarts=1, max_iter=20)
    for call in (lambda: result.log_likelihood(sim["observations"]),
                 lambda: fd.load_data(sim["observations"], model),
                 lambda: fd.FABPS(model).fit(sim).score(sim["observations"])):
        with pytest.raises(fd.FabdslError, match="numpy array of shape"):
            call()


def test_fused_viterbi_is_the_array_viterbi():
    """The pass with the log-densities inside it (closed-form models: an HMM, and the
    paper's POMDP with its policy) gives the array route's path and log-probability:
    ragged lengths, a missing observation, a long sequence on two threads."""
    from fabdsl import inference as inf
    from fabdsl.inference_fused import fused_viterbi

    if not kern.numba_available():
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(9)
    decoder = Decoder(gaussian_model(), gaussian_params(rng, 4))
    obs = rng.normal(0, 2, size=(3, 4000))
    obs[1, 17] = np.nan
    data = decoder.data({"observations": obs, "lengths": np.array([4000, 2500, 1])})
    reference = inf._viterbi(decoder.chain(data))
    for split_min in (1000, 10**9):
        path, log_prob = fused_viterbi(decoder, data, split_min=split_min)
        np.testing.assert_array_equal(path, reference[0])
        np.testing.assert_allclose(log_prob, reference[1], rtol=1e-12)
    # a model with a policy: both emissions in the pass, a missing observation among them
    model = fd.load_model("models/paper_synthetic.py")
    sim = fd.simulate(model, "examples/paper_synthetic.truth.json", n=3, T=3000, seed=0)
    sim["observations"][0, 5] = np.nan
    sim["lengths"] = np.array([3000, 7, 1])
    truth = Decoder(model, "examples/paper_synthetic.truth.json")
    data = truth.data(sim)
    reference = inf._viterbi(truth.chain(data))
    for split_min in (1000, 10**9):
        path, log_prob = fused_viterbi(truth, data, split_min=split_min)
        np.testing.assert_array_equal(path, reference[0])
        np.testing.assert_allclose(log_prob, reference[1], rtol=1e-12)
    # a mixture policy cannot be fused: the array route
    short = {k: v[:, :20] for k, v in sim.items() if k != "lengths"}
    mixed = fd.fit("models/paper_synthetic_mixture.py", short, restarts=1, max_iter=3,
                   moves=False).decoder()
    assert fused_viterbi(mixed, mixed.data(short)) is None


def test_without_numba_the_numpy_path_gives_the_same_decoding(monkeypatch):
    """Filter, smoother (the engine's numpy forward-backward) and Viterbi without numba,
    against the compiled ones, on a model with actions and ragged lengths."""
    from fabdsl.engine import fb_compiled

    model = fd.load_model("models/paper_synthetic.py")
    sim = fd.simulate(model, "examples/paper_synthetic.truth.json", n=5, T=30, seed=4)
    sim["lengths"] = np.array([30, 12, 1, 29, 7])
    decoder = Decoder(model, "examples/paper_synthetic.truth.json")
    compiled = decoder.decode(sim)
    monkeypatch.setattr(fb_compiled, "available", lambda: False)
    plain = decoder.decode(sim)
    for key, value in compiled.arrays().items():
        np.testing.assert_allclose(plain.arrays()[key], value, rtol=1e-12, atol=1e-12)


# Both compiled Viterbi routes in a fresh process, a long sequence split over two threads
# among them; prints the results and numba's cache hits and misses of every entry called
VITERBI_CHILD = r"""
import json, sys
import numpy as np
import fabdsl as fd
from fabdsl import inference_fused
from fabdsl.engine import decoding

rng = np.random.default_rng(0)
K, T = 3, 3000
log_e = rng.normal(size=(2, T, K))
A = (np.full((K, K), 0.1) + 0.7 * np.eye(K))[None]
log_p0 = np.log(np.full(K, 1 / K))
array = decoding.viterbi_compiled(log_e, log_p0, A, None, np.array([T, 40]), split_min=1000)
decoder = fd.Decoder(fd.load_model(sys.argv[1]), sys.argv[2])
data = decoder.data({"observations": rng.normal(0, 2, size=(2, T)),
                     "lengths": np.array([T, 40])})
fused = inference_fused.fused_viterbi(decoder, data, split_min=1000)
entries = ("_viterbi", "_split_forward", "_split_backward", "_trace_back",
           "_trace_forward")
modules = [decoding._array_module(), *inference_fused._modules.values()]
stats = [{"hits": sum(getattr(m, e).stats.cache_hits.values()),
          "misses": sum(getattr(m, e).stats.cache_misses.values())}
         for m in modules for e in entries]
print(json.dumps({"results": [[r[0].tolist(), r[1].tolist()] for r in (array, fused)],
                  "entries": stats, "modules": [m.__file__ for m in modules]}))
"""


def run_viterbi_child(tmp) -> dict:
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "FABDSL_CACHE_DIR": str(tmp / "fabdsl"),
           "NUMBA_CACHE_DIR": str(tmp / "numba"), "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", VITERBI_CHILD, "models/gaussian_hmm.py",
                          "examples/gaussian_hmm.truth.json"],
                         capture_output=True, text=True, env=env, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # two fresh processes compile the recursions
def test_a_second_process_loads_both_viterbi_routes_from_the_cache(tmp_path):
    """The recursions generated with each reader are compiled once per machine: a second
    process on the same cache loads every entry it calls (numba's cache stats) and gives
    the same bits."""
    if not kern.numba_available():
        pytest.skip("numba is not installed")
    first, second = run_viterbi_child(tmp_path), run_viterbi_child(tmp_path)
    assert len(first["entries"]) == 10  # two modules, five entries each
    # (an entry also called from another, _trace_back, compiles once per caller's types)
    assert all(e["hits"] == 0 and e["misses"] >= 1 for e in first["entries"])
    assert all(e["hits"] >= 1 and e["misses"] == 0 for e in second["entries"])
    assert second["results"] == first["results"]
    assert {str(tmp_path / "numba" / "fabdsl"), str(tmp_path / "fabdsl" / "kernels")} == {
        str(os.path.dirname(f)) for f in first["modules"]}
