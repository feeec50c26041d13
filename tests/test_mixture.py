"""Mixture policies (spec §4b): the nested component latent, its FAB factors, the exact
criterion, monotonicity, and the number of components J_k chosen per state."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import norm

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.io.data import dataset_from_arrays
from fabdsl.io.params import params_from_json, params_to_json
from fabdsl.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
TRUTH = json.loads((ROOT / "examples" / "paper_synthetic.truth.json").read_text())


def mixture_model(K_max=4, J=5, transition="nearest", min_weight=0.02):
    m = fd.Model("mix", states=fd.States(max=K_max), discount=0.9)
    s = m.state
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=s, scale=1))
    comp = fd.Normal(loc=fd.free(), scale=fd.free(fd.positive))
    m.act(a, fd.Mixture(comp, max_components=J, min_weight=min_weight))
    m.transition(fd.NearestRank(target=s + a) if transition == "nearest" else fd.Tabular())
    m.reward((-s**2 - a**2 + 10) / 10)
    return compile_model(m)


def one_gaussian_data(seed, n=100, T=30):
    """The paper's synthetic POMDP: one Gaussian policy per state (spec §6)."""
    gen = fd.load_model(ROOT / "models" / "paper_synthetic.py")
    return fd.simulate(gen, TRUTH, n=n, T=T, seed=seed)


def random_mixture_params(cm, K, J, rng):
    """Parameters of a K-state, J-component mixture policy with random values."""
    rows = []
    for k in range(K):
        w = rng.dirichlet(np.ones(J))
        comps = [{"loc": float(rng.normal(1, 1)), "scale": float(rng.uniform(0.5, 1.5))}
                 for _ in range(J)]
        rows.append({"value": float(k + 1), "observation": {},
                     "policy": {"weights": w.tolist(), "components": comps}})
    lam = np.array([0.6, 0.3, 0.1, 0.05, 0.05])[:K]
    obj = {"states": rows, "transition": {"probs": (lam / lam.sum()).tolist()}}
    states, params = params_from_json(cm, obj, "test")
    params["emissions"][1]["occupancy"] = rng.uniform(5, 50, size=(K, J))
    return states, params


def tiny_problem(seed=0, n=3, T=4, K=2, J=3, criterion="ml"):
    cm = mixture_model(K_max=K, J=J)
    rng = np.random.default_rng(seed)
    arrays = {"observations": rng.normal(1.5, 1, size=(n, T)),
              "actions": rng.normal(1, 1, size=(n, T)),
              "rewards": rng.normal(0, 1, size=(n, T))}
    data = dataset_from_arrays(cm, arrays)
    engine = Engine(cm.bind(data), FitOptions(criterion=criterion))
    states, params = random_mixture_params(cm, K, J, rng)
    return cm, data, engine, states, params, rng


def test_log_density_and_tilt_match_the_formulas():
    """log pi_k(a) = log sum_j c_kj N(a | m_kj, s_kj); the E-step term adds
    -D / (2 W_kj-bar) inside the sum; responsibilities and the inner penalty as in §4b."""
    cm, data, engine, states, params, _ = tiny_problem(seed=1)
    e = engine.p.emissions[1]
    pe = params["emissions"][1]
    values = cm.values[states]
    a = data.actions[..., 0]
    dens = norm.logpdf(a[..., None, None], pe["component.loc"][..., 0],
                       pe["component.scale"][..., 0])  # (n, T, K, J)
    log_c = np.log(pe["weights"])
    np.testing.assert_allclose(e.log_density(pe, values), logsumexp(log_c + dens, axis=-1),
                               rtol=1e-12)
    tilt = -0.5 * 2 / pe["occupancy"]
    np.testing.assert_allclose(e.estep_log_density(pe, values, True),
                               logsumexp(log_c + dens + tilt, axis=-1), rtol=1e-12)
    r = np.exp(log_c + dens + tilt - logsumexp(log_c + dens + tilt, axis=-1, keepdims=True))
    got = e.responsibilities(pe, values, True)  # (J, N, K) over observed steps
    np.testing.assert_allclose(np.moveaxis(got, 0, -1), r.reshape(-1, 2, 3), rtol=1e-12)
    assert e.inner_penalty(pe) == pytest.approx(np.sum(np.log(pe["occupancy"])), rel=1e-12)
    np.testing.assert_array_equal(e.state_dims(pe, 2), [2.0, 2.0])  # J_k - 1 weights


def brute_force_loglik(cm, data, states, params):
    """log p(o, a) by enumerating every state path (components summed in closed form)."""
    pe = params["emissions"][1]
    K = len(states)
    values = cm.values[states]
    lam = np.asarray(params["transition"]["probs"])
    total = 0.0
    for i in range(data.n_sequences):
        o, a = data.observations[i, :, 0], data.actions[i, :, 0]
        paths = []
        for path in itertools.product(range(K), repeat=len(o)):
            lp = np.log(1.0 / K)
            for t, k in enumerate(path):
                lp += norm.logpdf(o[t], values[k], 1)
                lp += logsumexp(np.log(pe["weights"][k]) + norm.logpdf(
                    a[t], pe["component.loc"][k, :, 0], pe["component.scale"][k, :, 0]))
                if t:
                    target = values[path[t - 1]] + a[t - 1]
                    order = np.lexsort((values, np.abs(values - target)))
                    rank = int(np.flatnonzero(order == k)[0])
                    lp += np.log(lam[rank]) if rank < len(lam) else -np.inf
            paths.append(lp)
        total += logsumexp(paths)
    return total


def test_ml_bound_at_the_posterior_is_the_log_likelihood():
    """Under ML with r the exact component posterior, E_q[log p*] + H(q) is log p(o, a):
    the inner bound is tight, checked against enumeration of every state path."""
    cm, data, engine, states, params, _ = tiny_problem(seed=2, K=3)
    logs = engine.estep_logs(states, params)
    w = engine.weights(states, None)
    res = engine.estep(states, params, logs, w, None, penalise=False)
    log_z = res.log_z
    bound = engine.bound_logs(states, params, params)
    value = engine.criterion(states, res.q, w, res.entropy, res.trans_stats, params, bound)
    expected = brute_force_loglik(cm, data, states, params)
    assert log_z == pytest.approx(expected, rel=1e-10)
    assert value == pytest.approx(expected, rel=1e-10)


def test_mstep_is_the_weighted_mle_of_each_component():
    """At fixed q and responsibilities: c_kj = W_kj / W_k and each component the
    (w q r)-weighted mean and standard deviation; against a direct numpy computation and
    a numerical optimisation of the same objective."""
    from scipy.optimize import minimize

    cm, data, engine, states, params, rng = tiny_problem(seed=3, n=20, T=10, K=2, J=2,
                                                         criterion="fic")
    e = engine.p.emissions[1]
    pe = params["emissions"][1]
    values = cm.values[states]
    q = rng.dirichlet(np.ones(2), size=data.mask.shape)
    weights = q * rng.uniform(0.5, 1.5, size=data.mask.shape)[..., None]
    new = e.mstep(weights, values, pe, penalise=True, shrink=0.0)
    r = e.responsibilities(pe, values, True)  # (J, N, K)
    a = data.actions[data.mask][:, 0]
    wqr = weights[data.mask][None] * r
    for k in range(2):
        W = wqr[:, :, k].sum(axis=1)
        np.testing.assert_allclose(new["weights"][k], W / W.sum(), rtol=1e-12)
        np.testing.assert_allclose(new["occupancy"][k], W, rtol=1e-12)
        for j in range(2):
            mean = np.sum(wqr[j, :, k] * a) / W[j]
            sd = np.sqrt(np.sum(wqr[j, :, k] * (a - mean) ** 2) / W[j])
            assert new["component.loc"][k, j, 0] == pytest.approx(mean, rel=1e-10)
            assert new["component.scale"][k, j, 0] == pytest.approx(sd, rel=1e-10)

            def nll(theta, k=k, j=j):
                return -np.sum(wqr[j, :, k] * norm.logpdf(a, theta[0], np.exp(theta[1])))

            opt = minimize(nll, [0.0, 0.0], method="BFGS", options={"gtol": 1e-9})
            assert opt.x[0] == pytest.approx(mean, abs=1e-5)
            assert np.exp(opt.x[1]) == pytest.approx(sd, abs=1e-5)


def with_inactive_slots(params, active):
    """The mixture parameters with only the `active` (K, J) slots in use, their weights
    renormalised; inactive slots keep their (unused) component parameters."""
    pe = {n: v.copy() for n, v in params["emissions"][1].items()}
    pe["active"] = active.astype(float)
    pe["weights"] = np.where(active, pe["weights"], 0.0)
    pe["weights"] /= pe["weights"].sum(axis=1, keepdims=True)
    pe["occupancy"] = np.where(active, pe["occupancy"], 0.0)
    return pe


# per state: all four, a run of two, a non-contiguous pair, one component
ACTIVE = np.array([[1, 1, 1, 1], [0, 1, 1, 0], [1, 0, 0, 1], [0, 0, 1, 0]], dtype=bool)


def test_inactive_slots_take_no_part_in_densities_posterior_and_bound():
    """With some slots inactive (runs, gaps, a lone component): the log-density, the
    tilted E-step term, the responsibilities (exactly 0 in inactive slots) and the
    criterion's bound sum_j r_j (log c_kj f_kj - log r_j) against scipy over the active
    components only."""
    cm, data, engine, states, params, rng = tiny_problem(seed=5, n=4, T=5, K=4, J=4,
                                                         criterion="fic")
    e = engine.p.emissions[1]
    pe = with_inactive_slots(params, ACTIVE)
    values = cm.values[states]
    a = data.actions[..., 0]
    dens = norm.logpdf(a[..., None, None], pe["component.loc"][..., 0],
                       pe["component.scale"][..., 0])  # (n, T, K, J)
    with np.errstate(divide="ignore"):
        log_c = np.where(ACTIVE, np.log(pe["weights"]), -np.inf)
        tilt = np.where(ACTIVE, -0.5 * 2 / pe["occupancy"], 0.0)
    np.testing.assert_allclose(e.log_density(pe, values), logsumexp(log_c + dens, axis=-1),
                               rtol=1e-12)
    joint = log_c + dens + tilt
    np.testing.assert_allclose(e.estep_log_density(pe, values, True),
                               logsumexp(joint, axis=-1), rtol=1e-12)
    r = np.exp(joint - logsumexp(joint, axis=-1, keepdims=True))  # 0 where inactive
    got = np.moveaxis(e.responsibilities(pe, values, True), 0, -1).reshape(r.shape)
    np.testing.assert_allclose(got, r, rtol=1e-12, atol=1e-300)
    assert np.all(got[..., ~ACTIVE] == 0.0)
    assert np.all(got[..., 3, 2] == 1.0)  # the lone component takes every row
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(r > 0, r * (np.log(pe["weights"]) + dens - np.log(r)), 0.0)
    np.testing.assert_allclose(e.bound_log_density(pe, pe, values, True), terms.sum(axis=-1),
                               rtol=1e-11)


def test_mstep_with_inactive_slots_refits_the_active_components_only():
    """The M-step with inactive slots: each active component the (w q r)-weighted mean
    and standard deviation, weights W_kj / W_k over the active ones, and every inactive
    slot's parameters, weight and occupancy left as they were (0 for the last two)."""
    cm, data, engine, states, params, rng = tiny_problem(seed=6, n=20, T=10, K=4, J=4,
                                                         criterion="fic")
    e = engine.p.emissions[1]
    pe = with_inactive_slots(params, ACTIVE)
    values = cm.values[states]
    q = rng.dirichlet(np.ones(4), size=data.mask.shape)
    weights = q * rng.uniform(0.5, 1.5, size=data.mask.shape)[..., None]
    new = e.mstep(weights, values, pe, penalise=True, shrink=0.0)
    np.testing.assert_array_equal(new["active"], ACTIVE.astype(float))
    r = e.responsibilities(pe, values, True)  # (J, N, K)
    a = data.actions[data.mask][:, 0]
    wqr = weights[data.mask][None] * r
    for k in range(4):
        W = wqr[:, :, k].sum(axis=1)
        np.testing.assert_allclose(new["weights"][k], W / W.sum(), rtol=1e-12)
        np.testing.assert_allclose(new["occupancy"][k], W, rtol=1e-12)
        for j in range(4):
            if not ACTIVE[k, j]:
                assert new["weights"][k, j] == 0.0 and new["occupancy"][k, j] == 0.0
                for name in ("component.loc", "component.scale"):
                    assert new[name][k, j, 0] == pe[name][k, j, 0]
                continue
            mean = np.sum(wqr[j, :, k] * a) / W[j]
            sd = np.sqrt(np.sum(wqr[j, :, k] * (a - mean) ** 2) / W[j])
            assert new["component.loc"][k, j, 0] == pytest.approx(mean, rel=1e-10)
            assert new["component.scale"][k, j, 0] == pytest.approx(sd, rel=1e-10)


@pytest.mark.parametrize("criterion", ["fic", "wfic", "ml"])
def test_criterion_never_decreases_with_mixture_policy(criterion):
    """Spec §4's guarantee with the nested latent: no shrinkage, recorded (fixed) weights:
    the exact criterion at (q, r, theta) never falls over 40 iterations."""
    cm = mixture_model(K_max=3, J=3, min_weight=0.0)
    arrays = one_gaussian_data(seed=5, n=30, T=20)
    arrays["rewards"] = np.random.default_rng(0).normal(size=arrays["actions"].shape)
    data = dataset_from_arrays(cm, {k: arrays[k] for k in ("observations", "actions",
                                                            "rewards")})
    engine = Engine(cm.bind(data), FitOptions(criterion=criterion, shrink_threshold=0.0,
                                              tol=0.0, init="kmeans"))
    state = engine.iterate(engine.start(np.random.default_rng(1)), 40)
    trace = np.array([h["wfic"] for h in state.history if "wfic" in h])
    assert len(trace) == 40 and not any("event" in h for h in state.history)
    drops = (trace[:-1] - trace[1:]) / np.abs(trace[:-1])
    assert drops.max() <= 1e-9, trace
    assert trace[-1] - trace[0] > 1e-4 * abs(trace[0])
    assert np.all(state.params["emissions"][1]["active"] == 1)


def test_result_parameters_round_trip_and_simulate():
    """A mixture policy's parameters survive JSON (result and truth files) and simulate."""
    cm, data, engine, states, params, rng = tiny_problem(seed=4, K=2, J=3)
    params["emissions"][1]["active"][1, 2] = 0.0
    w = params["emissions"][1]["weights"]
    w[1, 2] = 0.0
    w[1] /= w[1].sum()
    obj = params_to_json(cm, states, params)
    assert len(obj["states"][1]["policy"]["components"]) == 2
    states2, params2 = params_from_json(cm, json.loads(json.dumps(obj)), "round trip")
    values = cm.values[states]
    np.testing.assert_allclose(engine.emission_logs(states2, params2).parts[0][1],
                               engine.emission_logs(states, params).parts[0][1], rtol=1e-12)
    out = simulate(cm, states2, params2, 200, 5, rng)
    assert out["actions"].shape == (200, 5) and np.isfinite(out["actions"]).all()
    assert set(np.unique(out["states"])) <= set(states.tolist()) and values.size == 2


def selected_J(result):
    return [len(row["policy"]["components"]) for row in result.parameters()["states"]]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fic_selects_one_component_per_state(seed):
    """J_max = 5, one Gaussian per state, n*T = 3000: under FIC J = 1 in every state."""
    data = one_gaussian_data(seed)
    res = fd.fit(mixture_model(), data, criterion="fic", restarts=1, seed=0)
    assert res.n_states == 3
    assert selected_J(res) == [1, 1, 1]


@pytest.mark.parametrize("seed", [1, 2])
def test_wfic_selected_J_beats_the_one_component_refit(seed):
    """Under wFIC the reward-weighted action distribution need not be Gaussian (§4b): the
    selected J per state must have a higher exact criterion than the J = 1 refit."""
    data = one_gaussian_data(seed)
    res = fd.fit(mixture_model(), data, criterion="wfic", restarts=1, seed=0)
    ref = fd.fit(mixture_model(J=1), data, criterion="wfic", restarts=1, seed=0)
    assert selected_J(ref) == [1] * ref.n_states
    assert res.n_states == 3
    assert res.wfic >= ref.wfic - 1e-6 * abs(ref.wfic)
    print(f"seed {seed}: J = {selected_J(res)} wFIC {res.wfic:.2f}; J = 1 refit "
          f"{ref.wfic:.2f}")


def test_bimodal_state_gets_two_components():
    """A bimodal policy in state 2, unimodal in 1 and 3: J = (1, 2, 1) under FIC."""
    cm = mixture_model(K_max=4, J=4, transition="tabular")
    rows = [
        {"value": 1, "policy": {"weights": [1.0], "components": [{"loc": 0.5, "scale": 0.7}]}},
        {"value": 2, "policy": {"weights": [0.5, 0.5], "components": [
            {"loc": -1.5, "scale": 0.5}, {"loc": 2.5, "scale": 0.5}]}},
        {"value": 3, "policy": {"weights": [1.0], "components": [{"loc": 1.0, "scale": 0.5}]}},
    ]
    truth = {"states": rows, "transition": {"probs": [[0.8, 0.1, 0.1], [0.1, 0.8, 0.1],
                                                      [0.1, 0.1, 0.8]]}}
    data = fd.simulate(cm, truth, n=100, T=30, seed=7)
    res = fd.fit(cm, data, criterion="fic", restarts=1, seed=0)
    assert res.n_states == 3
    assert selected_J(res) == [1, 2, 1]
    comps = res.parameters()["states"][1]["policy"]["components"]
    np.testing.assert_allclose(sorted(c["loc"] for c in comps), [-1.5, 2.5], atol=0.2)


def test_declaration_errors_and_check_output():
    with pytest.raises(fd.ModelError, match="takes a family"):
        fd.Mixture("Normal")
    with pytest.raises(fd.ModelError, match="no free parameter"):
        fd.Mixture(fd.Normal(loc=0, scale=1))
    with pytest.raises(fd.ModelError, match="max_components=0"):
        fd.Mixture(fd.Normal(), max_components=0)
    with pytest.raises(fd.ModelError, match="min_weight"):
        fd.Mixture(fd.Normal(), min_weight=1.5)
    cm = compile_model(fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py").declaration)
    text = cm.describe()
    assert "free parameters per state: 3*J_k - 1" in text
    assert "at most 5 components per state" in text
    assert "each component: closed-form" in text


def test_a_part_reuses_w_q_and_the_reward_to_go_only_for_the_same_arrays():
    """A part keeps the last w q (for an M-step's next sum) and the last reward-to-go (for
    the weights after their summary); a different posterior or weights must not get the
    kept ones. Checked against the mixture's sums and the reward-to-go made afresh."""
    from fabdsl.engine.weights import reward_to_go

    cm = mixture_model(K_max=3, J=3)
    rng = np.random.default_rng(7)
    # no recorded rewards: the reward (-s^2 - a^2 + 10) / 10 depends on the state
    data = dataset_from_arrays(cm, {"observations": rng.normal(1.5, 1, size=(5, 6)),
                                    "actions": rng.normal(1, 1, size=(5, 6))})
    engine = Engine(cm.bind(data), FitOptions(criterion="wfic"))
    states, params = random_mixture_params(cm, 3, 3, rng)
    part = engine.data.parts.workers[0]
    e = engine.p.emissions[1]
    pe = params["emissions"][1]
    values = cm.values[states]
    source = ("params", pe, True, pe["active"] > 0)
    q1, q2 = (rng.dirichlet(np.ones(3), size=data.mask.shape) for _ in range(2))
    w1, w2 = (rng.uniform(0.5, 1.5, size=data.mask.shape) for _ in range(2))
    for q, w in [(q1, w1), (q1, w2), (q2, w2), (q1, w1.copy()), (q1, w1)]:
        got, _ = part.partial(q, w, 1, values, "occupancy", source)
        fresh, _ = e.partial(q * w[..., None], values, "occupancy", source)
        np.testing.assert_array_equal(got, fresh)
    p = engine.p
    assert not np.array_equal(p.step_rewards(values, q1), p.step_rewards(values, q2))
    for q in (q1, q2, q1.copy(), q2):
        expected = reward_to_go(p.step_rewards(values, q), p.mask, p.discount)
        np.testing.assert_array_equal(part.reward_to_go(q, states), expected)
    other = states[::-1]  # the same posterior array under other state values
    expected = reward_to_go(p.step_rewards(p.values[other], q2), p.mask, p.discount)
    assert not np.array_equal(expected, part.reward_to_go(q2, states))
    np.testing.assert_array_equal(part.reward_to_go(q2, other), expected)


def _mixture_observation_model():
    model = fd.Model("mixture-observation", states=2)
    o = model.observation(fd.Real())
    component = fd.Normal(loc=fd.free(), scale=fd.free(fd.positive))
    model.observe(o, fd.Mixture(component, max_components=2))
    return model


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("criterion", ["fic", "ml"])
def test_a_mixture_observation_with_every_observation_missing_fits(criterion):
    """Found by tests/test_fuzz_models.py: with no observed row the M-step's component
    weights were reshaped to (-1, 0), which numpy cannot infer (ValueError), and (in its
    long run) the start placed the centres at -inf, whose spread -inf - (-inf) numpy
    warned of. Nothing is observed, so the log-likelihood is log 1 = 0, and the
    parameters are the start's, finite."""
    data = {"observations": np.full((2, 3), np.nan)}
    result = fd.fit(_mixture_observation_model(), data, criterion=criterion, restarts=1,
                    max_iter=5)
    assert result.train_log_likelihood == pytest.approx(0.0, abs=1e-12)
    assert result.log_likelihood(data) == pytest.approx(0.0, abs=1e-12)
    assert all(np.isfinite(np.asarray(v, dtype=float)).all()
               for v in result.params["emissions"][0].values())


def test_a_component_below_one_step_is_penalised_zero_not_a_negative_amount():
    """(D_c / 2) log W_kj is taken as 0 where W_kj < 1, as the engine's log_count does for
    every other block: with every observation missing the lone component's W is 0 and its
    penalty was (2 / 2) log 1e-300 = -690.8, so FIC came out 690.8 above the
    log-likelihood (found by tests/test_fuzz_models.py)."""
    compiled = compile_model(_mixture_observation_model())
    data = {"observations": np.full((2, 3), np.nan)}
    emission = Engine(compiled.bind(dataset_from_arrays(compiled, data)),
                      FitOptions(criterion="fic")).p.emissions[0]
    params = {"active": np.array([[1.0, 1.0], [1.0, 0.0]]),
              "occupancy": np.array([[0.5, 3.0], [0.0, 7.0]])}
    D = 2  # a Normal component: loc and scale
    assert emission.inner_penalty(params) == pytest.approx(D / 2 * np.log(3.0), rel=1e-12)
    result = fd.fit(compiled, data, criterion="fic", restarts=1, max_iter=5)
    assert result.wfic <= result.train_log_likelihood + 1e-12
