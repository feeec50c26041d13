"""Off-policy evaluation from logs (spec §5b, fabdsl/offline.py).

* The model-marginal prefix likelihoods p_b(x_{1:t}) and p_e(x_{1:t}) equal a brute-force sum
  over every state path (paper model: Normal observations, nearest-rank transitions, the
  logged reward as an indicator; and without logged rewards), and so do the weights.
* Importance sampling with the target's own probabilities as propensities (the behaviour is
  the target) gives the logged mean discounted return exactly.
* On a 2-state discrete POMDP whose value is computed exactly by enumerating every path,
  every valid estimator's error shrinks as the logs grow.
* Splitting a step's emission into stages never changes the forward algorithm's total
  (hypothesis), and the weighted estimators' pure functions hold their identities.
* Without logged rewards, the model-expected reward keeps the estimators on the exact value.
* Bad propensities (0, negative, > 1 for a discrete action, NaN, wrong shape) and a result
  whose model does not match the logs are refused with a clear error.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_agent import nearest_rank_matrix

import fabdsl as fd
from fabdsl import offline
from fabdsl.engine import decoding
from fabdsl.errors import DataError, FabdslError, FabdslWarning

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
TRUTH = ROOT / "examples" / "paper_synthetic.truth.json"


def as_result(model, params: dict):
    """A FitResult holding the given parameters (no fit)."""
    obj = dict(params, wfic=0.0, log_likelihood=0.0, criterion="ml")
    obj["states"] = [dict(row, occupancy=1.0) for row in params["states"]]
    return fd.load_result(obj, model)


def normal_pdf(x, loc, scale):
    return np.exp(-0.5 * ((x - loc) / scale) ** 2) / (scale * np.sqrt(2 * np.pi))


def paper_params(policies):
    truth = fd.read_result(TRUTH)
    out = dict(truth)
    out["states"] = [dict(s, policy={"loc": m, "scale": sd})
                     for s, (m, sd) in zip(truth["states"], policies, strict=True)]
    return out


BEHAVIOUR_POLICIES = [(0.5, 1.0), (1.5, 1.5), (1.0, 0.5)]
TARGET_POLICIES = [(0.2, 0.8), (0.9, 1.1), (1.6, 0.7)]


# ---- brute force over state paths ----------------------------------------------------------

def brute_prefix(obs, acts, rewards, policy_b, policy_e):
    """log p_b(x_{1:t}) and log p_e(x_{1:t}) for one sequence, by enumerating state paths
    s_1..s_t (K = 3), with the target's beliefs also from enumeration."""
    values = np.array([1.0, 2.0, 3.0])
    lam = [0.6, 0.3, 0.1]
    p0 = np.full(3, 1 / 3)
    T = len(obs)

    def reward_ok(k, t):
        if rewards is None:
            return 1.0
        r = (-values[k] ** 2 - acts[t] ** 2 + 10) / 10
        return float(np.isclose(r, rewards[t], rtol=1e-9, atol=1e-12))

    def path_weight(path, with_policy):
        w = p0[path[0]]
        for t, k in enumerate(path):
            if t > 0:
                w *= nearest_rank_matrix(values, acts[t - 1], lam)[path[t - 1], k]
            w *= normal_pdf(obs[t], values[k], 1.0) * reward_ok(k, t)
            if with_policy:
                w *= normal_pdf(acts[t], *policy_b[k])
        return w

    log_pb, log_pe, log_target = [], [], 0.0
    for t in range(T):
        # the target's belief at t: observations to t, actions to t - 1, no policy terms, no
        # rewards (the agent does not see them)
        belief = np.zeros(3)
        for path in itertools.product(range(3), repeat=t + 1):
            w = p0[path[0]]
            for u, k in enumerate(path):
                if u > 0:
                    w *= nearest_rank_matrix(values, acts[u - 1], lam)[path[u - 1], k]
                w *= normal_pdf(obs[u], values[k], 1.0)
            belief[path[-1]] += w
        belief /= belief.sum()
        log_target += np.log(sum(belief[k] * normal_pdf(acts[t], *policy_e[k])
                                 for k in range(3)))
        paths = list(itertools.product(range(3), repeat=t + 1))
        log_pb.append(np.log(sum(path_weight(p, True) for p in paths)))
        log_pe.append(np.log(sum(path_weight(p, False) for p in paths)) + log_target)
    return np.array(log_pb), np.array(log_pe)


@pytest.mark.parametrize("with_rewards", [True, False])
def test_model_marginal_weights_equal_brute_force(with_rewards):
    model = fd.load_model(SYNTHETIC)
    behaviour = as_result(model, paper_params(BEHAVIOUR_POLICIES))
    target = as_result(model, paper_params(TARGET_POLICIES))
    logs = fd.simulate(model, TRUTH, n=3, T=4, seed=5, record_rewards=True)
    if not with_rewards:
        del logs["rewards"]
    dataset = fd.load_data(logs, model)
    _, terms = offline.log_terms(target, behaviour, dataset)
    mm = offline.marginal_weights(terms, dataset.lengths)
    for i in range(3):
        lb, le = brute_prefix(logs["observations"][i], logs["actions"][i],
                              logs["rewards"][i] if with_rewards else None,
                              BEHAVIOUR_POLICIES, TARGET_POLICIES)
        np.testing.assert_allclose(mm.log_pb[i], lb, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(mm.log_pe[i], le, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(mm.weights[i], np.exp(le - lb), rtol=1e-8)


def test_recorded_propensities_are_the_logger_density():
    """simulate's propensities are π_{s_t}(a_t) at the true state (scipy's density)."""
    from scipy import stats

    model = fd.load_model(SYNTHETIC)
    logs = fd.simulate(model, TRUTH, n=4, T=6, seed=2, record_propensities=True)
    pol = np.array(BEHAVIOUR_POLICIES)[logs["states"]]
    np.testing.assert_allclose(logs["propensities"],
                               stats.norm.pdf(logs["actions"], pol[..., 0], pol[..., 1]),
                               rtol=1e-12)


# ---- the behaviour is the target: the logged return exactly ---------------------------------

def test_is_with_the_target_as_behaviour_gives_the_logged_return():
    model = fd.load_model(SYNTHETIC)
    target = as_result(model, paper_params(TARGET_POLICIES))
    logs = fd.simulate(model, TRUTH, n=40, T=12, seed=9, record_rewards=True)
    logs["lengths"] = np.random.default_rng(0).integers(3, 13, size=40)
    forecast = target.predict_action(logs) if hasattr(target, "predict_action") else \
        fd.Decoder(target).predict_action(logs)
    mask = np.arange(12)[None, :] < logs["lengths"][:, None]
    with np.errstate(divide="ignore"):  # -inf past a length, replaced
        logs["propensities"] = np.where(mask, np.exp(forecast.log_density(logs["actions"])), 1.0)
    ev = fd.evaluate_offline(target, logs, estimators=["pdis", "wpdis"], n_boot=50, seed=1)
    disc = 0.9 ** np.arange(12)
    r = np.where(mask, logs["rewards"], 0.0)
    logged = float(np.mean((disc * r).sum(axis=1)))
    assert ev["pdis"].value == pytest.approx(logged, rel=1e-12, abs=1e-12)
    # WPDIS with weights all one is the per-step mean over the sequences still running
    per_step = (r.sum(axis=0) / mask.sum(axis=0)) @ disc
    assert ev["wpdis"].value == pytest.approx(per_step, rel=1e-12)
    np.testing.assert_allclose(ev["pdis"].ess, mask.sum(axis=0))


# ---- a discrete POMDP with an exact value ---------------------------------------------------

def tiny_model():
    m = fd.Model("ope-tiny", states=2, discount=0.8)
    s = m.state
    a = m.action(fd.Discrete(2))
    o = m.observation(fd.Discrete(2))
    m.observe(o, fd.Categorical())
    m.act(a, fd.Categorical())
    m.transition(fd.Tabular(by_action=True))
    m.reward(s * a - 0.3 * s)
    return m


TINY_OBS = [[0.8, 0.2], [0.3, 0.7]]
TINY_TRANS = [[[0.9, 0.1], [0.2, 0.8]], [[0.4, 0.6], [0.7, 0.3]]]


def tiny_params(policies):
    return {"states": [{"value": v, "observation": {"probs": ob}, "policy": {"probs": p}}
                       for v, ob, p in zip((1, 2), TINY_OBS, policies, strict=True)],
            "transition": {"by_action": True, "probs": TINY_TRANS},
            "initial": {"probs": [0.5, 0.5]}}


TINY_BEHAVIOUR = [[0.7, 0.3], [0.25, 0.75]]
TINY_TARGET = [[0.2, 0.8], [0.6, 0.4]]
TINY_T = 3


def exact_value(target) -> float:
    """V = Σ over every (s, o, a) path of its probability under the target in the true
    POMDP times its discounted return; π_e(a_t | h_t) from the agent on every history."""
    T, beta, vals = TINY_T, 0.8, np.array([1.0, 2.0])
    hist = list(itertools.product(itertools.product(range(2), repeat=T), repeat=2))
    obs = np.array([h[0] for h in hist])
    acts = np.array([h[1] for h in hist])
    pe = np.exp(fd.Decoder(target).predict_action(
        {"observations": obs, "actions": acts}).log_density(acts))
    total = 0.0
    for j in range(len(hist)):
        for path in itertools.product(range(2), repeat=T):
            p, g = 0.5, 0.0
            for t, k in enumerate(path):
                if t > 0:
                    p *= TINY_TRANS[acts[j, t - 1]][path[t - 1]][k]
                p *= TINY_OBS[k][obs[j, t]] * pe[j, t]
                g += beta**t * (vals[k] * acts[j, t] - 0.3 * vals[k])
            total += p * g
    return total


def test_every_valid_estimator_converges_to_the_exact_value():
    model = fd.load_model(tiny_model())
    truth = tiny_params(TINY_BEHAVIOUR)
    behaviour = as_result(model, truth)
    target = as_result(model, tiny_params(TINY_TARGET))
    value = exact_value(target)
    valid = [e for e, (_, _, ok) in offline.ESTIMATORS.items() if ok]
    errors = {e: [] for e in valid}
    sizes = (100, 4000)
    for n in sizes:
        for seed in range(4):
            logs = fd.simulate(model, truth, n=n, T=TINY_T, seed=100 + seed,
                               record_rewards=True, record_propensities=True)
            ev = fd.evaluate_offline(target, logs, behaviour=behaviour, n_boot=20,
                                     n_episodes=20 * n, n_rollouts=4, seed=seed, model_boot=0)
            for e in valid:
                errors[e].append(ev[e].value - value)
    for e in valid:
        small = np.sqrt(np.mean(np.square(errors[e][:4])))
        large = np.sqrt(np.mean(np.square(errors[e][4:])))
        # the error falls as 1/sqrt(n): 40 times the data, about 6 times less error
        assert large < 0.5 * small, (e, small, large)
        assert large < 0.05, (e, large)


# ---- pure functions -------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 6), st.integers(2, 4), st.integers(0, 2**31 - 1))
def test_stages_do_not_change_the_forward_total(n, T, K, seed):
    """Folding a step's emission in stages gives the same log-likelihood as one emission."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, T, K)) * 3
    b = rng.normal(size=(n, T, K)) * 3
    A = rng.dirichlet(np.ones(K), size=(2, K))
    index = rng.integers(0, 2, size=(n, T))
    p0 = rng.dirichlet(np.ones(K))
    lengths = rng.integers(1, T + 1, size=n)
    norm, before = offline.forward_stages([a, b], np.log(p0), A, index, lengths, keep=0)
    alpha, log_z = decoding.filter_numpy(a + b, np.log(p0), A, index, lengths)
    np.testing.assert_allclose(norm.sum(axis=(0, 2)), log_z, rtol=1e-10, atol=1e-10)
    # the filter before the first stage of t+1's successor is the one-step filter at t
    last = lengths - 1
    for i in range(n):
        post = before[i, last[i]] * np.exp(a[i, last[i]] + b[i, last[i]])
        np.testing.assert_allclose(post / post.sum(), alpha[i, last[i]], rtol=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(1, 6), st.integers(1, 4), st.integers(1, 3),
       st.integers(0, 2**31 - 1))
def test_compiled_staged_filter_equals_the_numpy_loop(n, T, K, S, seed):
    """Ragged lengths, one or several matrices, impossible stages (-inf everywhere at a
    step, and a state ruled out)."""
    pytest.importorskip("numba")
    from fabdsl.engine import staged_filter

    rng = np.random.default_rng(seed)
    stages = [rng.normal(size=(n, T, K)) * 3 for _ in range(S)]
    stages[0][rng.random((n, T)) < 0.1] = -np.inf
    stages[-1][..., 0][rng.random((n, T)) < 0.3] = -np.inf
    M = int(rng.integers(1, 3))
    A = rng.dirichlet(np.ones(K), size=(M, K))
    index = rng.integers(0, M, size=(n, T)) if M > 1 else None
    p0 = rng.dirichlet(np.ones(K))
    lengths = rng.integers(0, T + 1, size=n)
    keep = int(rng.integers(0, S))
    got = staged_filter.forward_stages(stages, np.log(p0), A, index, lengths, keep=keep)
    idx = np.zeros((n, T), dtype=np.int64) if index is None else index
    ref = staged_filter._forward_stages_numpy(stages, p0, A[:1] if M == 1 else A, idx,
                                               lengths, keep)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[1], ref[1], rtol=1e-12, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 5), st.floats(0.01, 100), st.integers(0, 2**31 - 1))
def test_wpdis_ignores_a_common_scale_and_dr_with_exact_q_has_no_reward_noise(n, T, c, seed):
    rng = np.random.default_rng(seed)
    rho = rng.exponential(size=(n, T))
    r = rng.normal(size=(n, T))
    mask = np.ones((n, T), dtype=bool)
    assert offline.wpdis_value(c * rho, r, mask, 0.9) == pytest.approx(
        offline.wpdis_value(rho, r, mask, 0.9), rel=1e-9, abs=1e-12)
    # with Q̂ = r and V̂ = 0 every ρ r term cancels: DR is 0 whatever the weights
    np.testing.assert_allclose(offline.dr_terms(rho, r, r, np.zeros((n, T)), mask, 0.9), 0.0,
                               atol=1e-9)
    counts = offline.bootstrap_counts(n, 7, rng)
    assert counts.shape == (7, n) and np.all(counts.sum(axis=1) == n)


# ---- refusals -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def paper_logs():
    model = fd.load_model(SYNTHETIC)
    logs = fd.simulate(model, TRUTH, n=6, T=5, seed=1, record_rewards=True,
                       record_propensities=True)
    return model, logs


@pytest.mark.parametrize("bad, match", [
    (0.0, "not positive"), (-0.2, "not positive"), (np.nan, "not finite")])
def test_bad_propensities_are_refused(paper_logs, bad, match):
    model, logs = paper_logs
    props = logs["propensities"].copy()
    props[2, 3] = bad
    with pytest.raises(DataError, match=rf"'propensities' is {match}.*sequence 2, step 3"):
        fd.load_data(dict(logs, propensities=props), model)


def test_propensities_of_the_wrong_shape_are_refused(paper_logs):
    model, logs = paper_logs
    with pytest.raises(DataError, match=r"'propensities' needs shape \(6, 5\)"):
        fd.load_data(dict(logs, propensities=logs["propensities"][:, :4]), model)


def test_a_discrete_propensity_above_one_is_refused():
    model = fd.load_model(tiny_model())
    logs = fd.simulate(model, tiny_params(TINY_BEHAVIOUR), n=4, T=3, seed=0,
                       record_propensities=True)
    assert np.all((logs["propensities"] > 0) & (logs["propensities"] <= 1))
    props = logs["propensities"].copy()
    props[1, 0] = 1.2
    with pytest.raises(DataError, match=r"above 1, but the action is discrete.*sequence 1, "
                                        r"step 0"):
        fd.load_data(dict(logs, propensities=props), model)


def test_propensities_past_a_length_are_ignored(paper_logs):
    model, logs = paper_logs
    props = logs["propensities"].copy()
    props[0, 4] = np.nan
    data = fd.load_data(dict(logs, propensities=props, lengths=np.array([4, 5, 5, 5, 5, 5])),
                        model)
    assert np.isfinite(data.propensities).all()


def test_a_result_whose_model_does_not_match_the_logs_is_refused(paper_logs):
    _, logs = paper_logs
    tiny = fd.load_model(tiny_model())
    target = as_result(tiny, tiny_params(TINY_TARGET))
    with pytest.raises(FabdslError, match="observations"):
        fd.evaluate_offline(target, logs, n_boot=10)
    paper = as_result(fd.load_model(SYNTHETIC), paper_params(TARGET_POLICIES))
    with pytest.raises(FabdslError, match="does not match"):
        fd.evaluate_offline(paper, logs, behaviour=as_result(tiny,
                                                             tiny_params(TINY_BEHAVIOUR)))


def test_recorded_estimators_need_propensities(paper_logs):
    model, logs = paper_logs
    target = as_result(model, paper_params(TARGET_POLICIES))
    plain = {k: v for k, v in logs.items() if k != "propensities"}
    with pytest.raises(DataError, match="need the logger's propensities"):
        fd.evaluate_offline(target, plain, estimators=["pdis"])
    ev = fd.evaluate_offline(target, plain, n_boot=10, n_episodes=50, n_rollouts=2,
                             model_boot=2)
    assert "pdis" not in ev.estimates and ev.default == offline.DEFAULT


# ---- the confounding trap, and weights that must agree ---------------------------------------

STATE_DRIVEN = [[0.95, 0.05], [0.05, 0.95]]  # the logger's action nearly reveals its state


def test_confounded_history_propensities_are_biased():
    """The behaviour saw the state: the history propensity's IS is far off the exact value
    on 20000 logs, where the valid estimators are within a few hundredths."""
    model = fd.load_model(tiny_model())
    truth = tiny_params(STATE_DRIVEN)
    target = as_result(model, tiny_params(TINY_TARGET))
    value = exact_value(target)
    logs = fd.simulate(model, truth, n=20000, T=TINY_T, seed=1, record_rewards=True,
                       record_propensities=True)
    # the weights of this logger degenerate: the warning names its threshold
    with pytest.warns(FabdslWarning, match=r"threshold 0.05 x n"):
        ev = fd.evaluate_offline(target, logs, behaviour=as_result(model, truth), n_boot=20,
                                 n_episodes=2000, n_rollouts=2, seed=1, model_boot=0)
    assert ev["history_wpdis"].value - value > 0.3
    assert not ev["history_wpdis"].valid
    lo, hi = ev["history_wpdis"].interval
    assert not lo <= value <= hi
    for name in ("dr", "mm_dr", "wpdis"):
        assert abs(ev[name].value - value) < 0.08, name


def test_marginal_weights_are_the_propensity_ratios_when_rewards_reveal_the_state():
    """r = s a - 0.3 s differs for every (s, a): given the logged rewards the state path is
    known, so p_e(x_{1:t}) / p_b(x_{1:t}) with the true behaviour model is Π π_e / π_b."""
    model = fd.load_model(tiny_model())
    truth = tiny_params(TINY_BEHAVIOUR)
    target = as_result(model, tiny_params(TINY_TARGET))
    logs = fd.simulate(model, truth, n=50, T=TINY_T, seed=4, record_rewards=True,
                       record_propensities=True)
    dataset = fd.load_data(logs, model)
    _, terms = offline.log_terms(target, as_result(model, truth), dataset)
    mm = offline.marginal_weights(terms, dataset.lengths)
    rho = offline.cumulative_ratios(terms.log_target, np.log(logs["propensities"]),
                                    dataset.mask)
    np.testing.assert_allclose(mm.weights, rho, rtol=1e-10)


def test_model_based_interval_from_refits(paper_logs):
    model, logs = paper_logs
    target = as_result(model, paper_params(TARGET_POLICIES))
    behaviour = as_result(model, paper_params(BEHAVIOUR_POLICIES))
    refits = offline.bootstrap_refits(behaviour, logs, 4, seed=3)
    assert len(refits) == 4 and all(r.n_states == 3 for r in refits)
    mc = fd.evaluate_offline(target, logs, behaviour=behaviour, estimators=["model_based"],
                             n_episodes=500, seed=2, model_boot=0)
    boot = fd.evaluate_offline(target, logs, behaviour=behaviour, estimators=["model_based"],
                               n_episodes=500, seed=2, model_boot=refits)
    assert boot["model_based"].value == mc["model_based"].value  # the same simulation
    width = np.diff(boot["model_based"].interval)[0]
    assert width > np.diff(mc["model_based"].interval)[0]
    assert "refit" in boot["model_based"].interval_method
    assert "Monte-Carlo only" in mc["model_based"].interval_method
    with pytest.raises(FabdslError, match="model_boot"):
        fd.evaluate_offline(target, logs, behaviour=behaviour, estimators=["model_based"],
                            model_boot=-1)


# ---- the command line -----------------------------------------------------------------------

def test_cli_simulate_records_propensities_and_evaluate_reads_them(tmp_path):
    import json

    from fabdsl.cli import main

    logs = tmp_path / "logs.npz"
    assert main(["simulate", SYNTHETIC, "--params", str(TRUTH), "--n", "20", "--T", "30",
                 "--seed", "1", "--record-rewards", "-o", str(logs)]) == 0
    arrays = np.load(logs)
    assert "propensities" in arrays.files
    plain = tmp_path / "plain.npz"
    assert main(["simulate", SYNTHETIC, "--params", str(TRUTH), "--n", "2", "--T", "3",
                 "--no-propensities", "-o", str(plain)]) == 0
    assert "propensities" not in np.load(plain).files
    res = fd.fit(SYNTHETIC, {k: arrays[k] for k in ("observations", "actions")},
                 criterion="fic", restarts=1, seed=1)
    res_path = tmp_path / "fic.json"
    res.save(res_path)
    out = tmp_path / "offline.json"
    assert main(["evaluate", str(res_path), "--data", str(logs), "--model", SYNTHETIC,
                 "--boot", "50", "--model-boot", "3", "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["default_estimator"] == offline.DEFAULT
    assert written["value"] == written["estimates"][offline.DEFAULT]["estimate"]
    assert written["propensities_recorded"] is True and written["seed"] == 0
    assert set(written["estimates"]) == set(offline.ESTIMATORS)


def test_cli_evaluate_needs_one_mode(tmp_path, capsys):
    from fabdsl.cli import main

    assert main(["evaluate", "r.json"]) != 0
    assert "--env ENV_MODEL --params JSON) or logs" in capsys.readouterr().err
    assert main(["evaluate", "r.json", "--data", "x.npz", "--env", SYNTHETIC,
                 "--params", str(TRUTH)]) != 0
    assert "not both" in capsys.readouterr().err


def test_a_wrong_model_is_flagged_by_the_doubly_robust_interval():
    """The model-based estimate rests on the fitted POMDP; with the transitions of the
    other action (a wrong model) it leaves the interval of DR, which the logger's
    propensities keep unbiased, and says so."""
    model = fd.load_model(tiny_model())
    truth = tiny_params(TINY_BEHAVIOUR)
    wrong = tiny_params(TINY_BEHAVIOUR)
    wrong["transition"] = {"by_action": True, "probs": TINY_TRANS[::-1]}
    wrong["states"] = [dict(s, observation={"probs": o}) for s, o
                       in zip(wrong["states"], TINY_OBS[::-1], strict=True)]
    target = as_result(model, tiny_params(TINY_TARGET))
    value = exact_value(target)
    logs = fd.simulate(model, truth, n=4000, T=TINY_T, seed=3, record_rewards=True,
                       record_propensities=True)
    ev = fd.evaluate_offline(target, logs, behaviour=as_result(model, wrong), n_boot=200,
                             n_episodes=20000, n_rollouts=2, seed=3, model_boot=0,
                             estimators=["model_based", "dr"])
    assert ev.default == "model_based"
    lo, hi = ev["dr"].interval
    assert lo <= value <= hi
    assert not lo <= ev["model_based"].value <= hi
    assert any("outside the doubly robust interval" in w for w in ev["model_based"].warnings)


def test_without_logged_rewards_the_model_expected_reward_is_used():
    """No rewards in the logs: E_e[r(s_t, a_t) | x_{1:t}] from the policy-free filter (spec
    §5b) keeps the estimators on the exact value, with the true behaviour model."""
    model = fd.load_model(tiny_model())
    truth = tiny_params(TINY_BEHAVIOUR)
    target = as_result(model, tiny_params(TINY_TARGET))
    value = exact_value(target)
    logs = fd.simulate(model, truth, n=20000, T=TINY_T, seed=8, record_propensities=True)
    ev = fd.evaluate_offline(target, logs, behaviour=as_result(model, truth), n_boot=20,
                             n_episodes=2000, n_rollouts=2, seed=8, model_boot=0,
                             estimators=["pdis", "dr", "mm_pdis", "mm_dr"])
    assert ev.rewards.startswith("model-expected")
    for name in ("pdis", "dr", "mm_pdis", "mm_dr"):
        assert abs(ev[name].value - value) < 0.05, (name, ev[name].value, value)
