"""The deployed agent and its evaluation (spec §5).

* The belief is the exact filtering distribution p(s_t | o_0..t, a_0..t-1): compared with a
  brute-force sum over every state path (T <= 4, K = 3), for nearest-rank (ties included)
  and action-dependent tabular transitions, through both the logged-data filter and the
  step-by-step API.
* The step-by-step API (`Agent`, `Environment`) reproduces the batch (`evaluate`,
  `AgentBatch`) for the same seed.
* On a 2-state environment whose observations reveal the state, the evaluation of a
  policy matches its analytic expected discounted reward within the 95 % interval.
* `fabdsl evaluate` end to end on a quick fit of the paper's example, and its errors.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

import fabdsl as fd
from fabdsl.cli import main
from fabdsl.errors import FabdslWarning

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
MIXTURE = str(ROOT / "models" / "paper_synthetic_mixture.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
DATA = str(ROOT / "examples" / "paper_synthetic.npz")
DISCRETE = str(ROOT / "tests" / "models" / "discrete_actions.py")
HMM = str(ROOT / "models" / "gaussian_hmm.py")
HMM_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")


# ---- brute-force filtering ------------------------------------------------------------------

def normal_pdf(x, loc, scale):
    return np.exp(-0.5 * ((x - loc) / scale) ** 2) / (scale * np.sqrt(2 * np.pi))


def brute_force_filter(p0, obs_lik, trans):
    """p(s_t | o_0..t, a_0..t-1) by summing over every path s_0..s_t.

    obs_lik[t][k] = p_o(o_t | k); trans[t][k', k] = p(s_{t+1} = k | s_t = k', a_t)."""
    K, T = len(p0), len(obs_lik)
    out = []
    for t in range(T):
        marg = np.zeros(K)
        for path in itertools.product(range(K), repeat=t + 1):
            w = p0[path[0]] * obs_lik[0][path[0]]
            for j in range(1, t + 1):
                w *= trans[j - 1][path[j - 1], path[j]] * obs_lik[j][path[j]]
            marg[path[-1]] += w
        out.append(marg / marg.sum())
    return np.array(out)


def nearest_rank_matrix(values, action, lam):
    """p(k | k', a) = lam[rank of k by |v_k - (v_k' + a)|], ties to the smaller value."""
    K = len(values)
    P = np.zeros((K, K))
    for kp in range(K):
        target = values[kp] + action
        order = sorted(range(K), key=lambda k: (abs(values[k] - target), values[k]))
        for rank, k in enumerate(order):
            P[kp, k] = lam[rank]
    return P


def nearest_rank_model():
    m = fd.Model("nr-belief", states=3, discount=0.9)
    s = m.state
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=s, scale=0.8))
    m.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.transition(fd.NearestRank(target=s + a))
    m.initial(fd.Learned())
    m.reward(-(s**2) - a**2 + 10)
    return m


NR_PARAMS = {
    "states": [{"value": v, "policy": {"loc": loc, "scale": sc}}
               for v, loc, sc in [(1, 0.5, 1.0), (2, 1.5, 1.5), (3, 1.0, 0.5)]],
    "transition": {"probs": [0.6, 0.3, 0.1]},
    "initial": {"probs": [0.5, 0.3, 0.2]},
}


def tabular_model():
    m = fd.Model("tab-belief", states=3, discount=0.8)
    s = m.state
    a = m.action(fd.Discrete(2))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.act(a, fd.Categorical())
    m.transition(fd.Tabular(by_action=True))
    m.reward(s * a)
    return m


TAB_TRANS = np.array([[[0.7, 0.2, 0.1], [0.1, 0.8, 0.1], [0.3, 0.3, 0.4]],
                      [[0.1, 0.1, 0.8], [0.5, 0.25, 0.25], [0.05, 0.9, 0.05]]])
TAB_OBS = [(-1.0, 0.7), (0.5, 1.2), (1.5, 0.4)]
TAB_PARAMS = {
    "states": [{"value": v, "observation": {"loc": loc, "scale": sc},
                "policy": {"probs": p}}
               for v, (loc, sc), p in zip((1, 2, 3), TAB_OBS,
                                          ([0.6, 0.4], [0.3, 0.7], [0.5, 0.5]), strict=True)],
    "transition": {"by_action": True, "probs": TAB_TRANS.tolist()},
}


def nr_brute(obs, acts):
    values = np.array([1.0, 2.0, 3.0])
    lik = [normal_pdf(o, values, 0.8) for o in obs]
    trans = [nearest_rank_matrix(values, a, [0.6, 0.3, 0.1]) for a in acts]
    return brute_force_filter(np.array([0.5, 0.3, 0.2]), lik, trans)


def tab_brute(obs, acts):
    lik = [np.array([normal_pdf(o, loc, sc) for loc, sc in TAB_OBS]) for o in obs]
    trans = [TAB_TRANS[int(a)] for a in acts]
    return brute_force_filter(np.full(3, 1 / 3), lik, trans)


# actions 0.5 and -0.5 put v + a half-way between two states: the tie rule matters
NR_CASES = [([0.3, 2.5, 1.7, 3.2], [0.5, -1.2, 0.9]),
            ([2.9, 0.1, 1.1, 2.2], [-0.5, 1.5, 0.0])]
TAB_CASES = [([-0.8, 1.4, 0.2, 1.7], [1, 0, 1]),
             ([1.6, 1.5, -1.3, 0.4], [0, 0, 1])]


@pytest.mark.parametrize("build,params,brute,cases", [
    (nearest_rank_model, NR_PARAMS, nr_brute, NR_CASES),
    (tabular_model, TAB_PARAMS, tab_brute, TAB_CASES),
], ids=["nearest-rank", "tabular-by-action"])
def test_belief_is_the_exact_filter(build, params, brute, cases):
    agent = fd.AgentBatch(build(), params, n_agents=len(cases))
    obs = np.array([c[0] for c in cases])
    acts = np.array([c[1] + [0] for c in cases], dtype=float)  # the last action is unused
    filtered = agent.beliefs(obs, acts)
    single = fd.Agent(build(), params)
    for i, (o, a) in enumerate(cases):
        expected = brute(o, a)
        np.testing.assert_allclose(filtered[i], expected, rtol=0, atol=1e-12)
        single.reset()
        np.testing.assert_allclose(single.belief, agent.belief[0], atol=0)  # the prior p0
        for t in range(len(o)):  # the step-by-step API: the same numbers
            b = single.observe(o[t], None if t == 0 else a[t - 1])
            np.testing.assert_allclose(b, expected[t], rtol=0, atol=1e-12)
        np.testing.assert_allclose(single.belief, expected[-1], rtol=0, atol=1e-12)


def test_transition_matrices_match_step_probs_per_from_state():
    agent = fd.AgentBatch(nearest_rank_model(), NR_PARAMS, n_agents=2)
    M = agent.transition_matrices(np.array([[0.5], [-1.2]]))
    values = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(M[0], nearest_rank_matrix(values, 0.5, [0.6, 0.3, 0.1]))
    np.testing.assert_allclose(M[1], nearest_rank_matrix(values, -1.2, [0.6, 0.3, 0.1]))


# ---- step by step equals batch --------------------------------------------------------------

def test_step_by_step_reproduces_evaluate_for_the_same_seed():
    m = nearest_rank_model()
    ev = fd.evaluate(NR_PARAMS, m, NR_PARAMS, n_agents=1, n_steps=15, seed=5, model=m)
    env_seed, agent_seed = np.random.SeedSequence(5).spawn(2)
    env = fd.Environment(m, NR_PARAMS, n_envs=1, seed=env_seed)
    agent = fd.Agent(m, NR_PARAMS, seed=agent_seed)
    obs = env.reset()
    total = 0.0
    for t in range(15):
        action = agent.act(obs[0])
        assert isinstance(action, float)
        obs, r = env.step([action])
        total += 0.9**t * r[0]
    assert total == pytest.approx(ev.returns[0], abs=1e-12)
    assert ev.n_agents == 1 and np.isnan(ev.stderr)


def test_batch_beliefs_equal_single_agents_fed_the_same_history():
    m = tabular_model()
    n, T = 6, 8
    env = fd.Environment(m, TAB_PARAMS, n_envs=n, seed=3)
    batch = fd.AgentBatch(m, TAB_PARAMS, n_agents=n, seed=4)
    obs_hist, act_hist, beliefs = [], [], []
    obs = env.reset()
    for _ in range(T):
        action = batch.act(obs)
        assert action.dtype.kind == "i" and action.shape == (n,)
        obs_hist.append(obs)
        act_hist.append(action)
        beliefs.append(batch.belief)
        obs, _ = env.step(action)
    obs_hist, act_hist = np.array(obs_hist).T, np.array(act_hist).T
    beliefs = np.array(beliefs).transpose(1, 0, 2)
    np.testing.assert_allclose(batch.beliefs(obs_hist, act_hist), beliefs, atol=1e-14)
    for i in range(n):
        single = fd.Agent(m, TAB_PARAMS)
        for t in range(T):
            b = single.observe(obs_hist[i, t], None if t == 0 else act_hist[i, t - 1])
            np.testing.assert_allclose(b, beliefs[i, t], atol=1e-14)
    # and the first four steps against the brute force, on the agents' own actions
    np.testing.assert_allclose(beliefs[0, :4], tab_brute(obs_hist[0, :4], act_hist[0, :3]),
                               rtol=0, atol=1e-12)


def test_a_single_agent_is_a_batch_of_one():
    m = nearest_rank_model()
    single = fd.Agent(m, NR_PARAMS, seed=11)
    batch = fd.AgentBatch(m, NR_PARAMS, n_agents=1, seed=11)
    for o in [0.4, 2.2, 3.1, 1.0]:
        assert single.act(o) == batch.act(np.array([o]))[0]
        np.testing.assert_array_equal(single.belief, batch.belief[0])


def test_mixture_policy_samples_the_belief_weighted_mixture():
    params = {
        "states": [
            {"value": 1, "policy": {"weights": [0.5, 0.5], "components": [
                {"loc": -2.0, "scale": 0.3}, {"loc": 0.0, "scale": 0.3}]}},
            {"value": 2, "policy": {"weights": [1.0], "components": [
                {"loc": 4.0, "scale": 0.5}]}},
        ],
        "transition": {"probs": [0.7, 0.3]},
    }
    n = 20000
    batch = fd.AgentBatch(MIXTURE, params, n_agents=n, seed=0)
    actions = batch.act(np.full(n, 1.3))
    b = batch.belief[0]
    expected = b[0] * (-1.0) + b[1] * 4.0
    second = b[0] * (0.5 * (4 + 0.09) + 0.5 * 0.09) + b[1] * (16 + 0.25)
    sd = np.sqrt(second - expected**2)
    assert abs(actions.mean() - expected) < 4 * sd / np.sqrt(n)
    assert np.mean(actions > 2) == pytest.approx(b[1], abs=4 * np.sqrt(b[1] * b[0] / n))


# ---- evaluation against an analytic expected reward -----------------------------------------

def revealing_model():
    """2 states whose observations reveal the state (N(10 s, 0.01²)): the belief is exact.

    Transitions do not depend on the action, so the best state-conditional policy is the
    greedy one: a = 1 in state 1 (r = 1 > 0), a = 0 in state 2 (r = 2 > 0.5)."""
    m = fd.Model("revealing", states=2, discount=0.9)
    s = m.state
    a = m.action(fd.Discrete(2))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=10 * s, scale=0.01))
    m.act(a, fd.Categorical())
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    m.reward(2 * (s - 1) + a - 2.5 * (s - 1) * a)
    return m


REWARD = np.array([[0.0, 1.0], [2.0, 0.5]])  # r(state, action)
P = np.array([[0.8, 0.2], [0.3, 0.7]])
P0 = np.array([0.6, 0.4])


def revealing_params(policy):
    return {"states": [{"value": 1, "policy": {"probs": policy[0]}},
                       {"value": 2, "policy": {"probs": policy[1]}}],
            "transition": {"probs": P.tolist()}, "initial": {"probs": P0.tolist()}}


def analytic_value(policy, n_steps, beta=0.9):
    """Σ_t β^t E[r(s_t, a_t)], the state distribution propagated exactly."""
    d, total = P0.copy(), 0.0
    per_state = np.sum(np.array(policy) * REWARD, axis=1)
    for t in range(n_steps):
        total += beta**t * d @ per_state
        d = d @ P
    return total


@pytest.mark.parametrize("policy", [[[0.7, 0.3], [0.4, 0.6]], [[0.0, 1.0], [1.0, 0.0]]],
                         ids=["stochastic", "best"])
def test_evaluation_matches_the_analytic_expected_reward(policy):
    m = revealing_model()
    truth = revealing_params(policy)
    n_agents, n_steps = 4000, 40
    value = analytic_value(policy, n_steps)
    ev = fd.evaluate(truth, m, truth, n_agents=n_agents, n_steps=n_steps, seed=1, model=m)
    lo, hi = ev.interval
    assert lo <= value <= hi, (value, ev.summary())
    assert hi - lo < 0.15  # returns lie in [0, 20]: the interval is not absurdly wide
    half = sps.t.ppf(0.975, n_agents - 1) * np.std(ev.returns, ddof=1) / np.sqrt(n_agents)
    assert ev.mean == pytest.approx(np.mean(ev.returns))
    assert hi - ev.mean == pytest.approx(half)
    oracle = fd.evaluate_oracle(m, truth, n_agents=n_agents, n_steps=n_steps, seed=2)
    assert oracle.interval[0] <= value <= oracle.interval[1], oracle.summary()


def test_revealing_belief_is_exact_and_the_best_policy_wins():
    m = revealing_model()
    env = fd.Environment(m, revealing_params([[0.5, 0.5], [0.5, 0.5]]), n_envs=50, seed=0)
    agents = fd.AgentBatch(m, revealing_params([[0.5, 0.5], [0.5, 0.5]]), n_agents=50)
    obs = env.reset()
    for _ in range(5):
        agents.act(obs)
        np.testing.assert_array_equal(agents.belief, np.eye(2)[env.state])
        obs, _ = env.step(agents.choose())
    best = analytic_value([[0, 1], [1, 0]], 40)
    for other in ([[0.7, 0.3], [0.4, 0.6]], [[1, 0], [0, 1]], [[0.5, 0.5], [0.5, 0.5]]):
        assert analytic_value(other, 40) < best


# ---- the command line -----------------------------------------------------------------------

def run(capsys, argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    path = tmp_path_factory.mktemp("evaluate") / "ps.result.json"
    rc = main(["fit", SYNTHETIC, DATA, "--restarts", "1", "--max-states", "4", "--quiet",
               "--out", str(path)])
    assert rc == 0
    return path


def test_cli_evaluate_end_to_end(capsys, tmp_path, fitted):
    out_json = tmp_path / "eval.json"
    rc, out, err = run(capsys, ["evaluate", fitted, "--env", SYNTHETIC, "--params", TRUTH,
                                "--agents", 200, "--steps", 50, "--seed", 3, "--oracle",
                                "--json", out_json])
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0] == f"agent: result file {fitted} (model 'paper-synthetic', K = 3)"
    assert lines[1].startswith("environment: model 'paper-synthetic' with parameters file")
    assert lines[2].startswith("mean discounted reward ")
    assert "95% interval [" in lines[2] and "200 agents x 50 steps, discount 0.9" in lines[2]
    assert lines[3].startswith("oracle (sees the true state): mean discounted reward")
    saved = json.loads(out_json.read_text())
    ev = saved["agent"]
    assert len(ev["returns"]) == 200 and ev["n_steps"] == 50 and ev["seed"] == 3
    assert ev["interval_95"][0] < ev["mean_discounted_reward"] < ev["interval_95"][1]
    assert f"{ev['mean_discounted_reward']:.4f}" in lines[2]
    assert np.mean(ev["returns"]) == pytest.approx(ev["mean_discounted_reward"])
    # the same through the Python API
    api = fd.evaluate(str(fitted), SYNTHETIC, TRUTH, n_agents=200, n_steps=50, seed=3)
    assert api.mean == pytest.approx(ev["mean_discounted_reward"], abs=1e-12)
    assert saved["oracle"]["n_agents"] == 200


def fail(capsys, argv):
    escaped = None
    try:
        rc = main([str(a) for a in argv])
    except Exception as exc:  # a user error must never escape as an exception
        escaped = exc
    assert escaped is None, f"raised {type(escaped).__name__}: {escaped}"
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert err.startswith("fabdsl: error:") and "Traceback" not in err
    assert err.strip().count("\n") == 0, err
    return err


def test_cli_evaluate_errors(capsys, tmp_path, fitted):
    base = ["--env", SYNTHETIC, "--params", TRUTH]
    err = fail(capsys, ["evaluate", tmp_path / "none.json", *base])
    assert f"result file {tmp_path / 'none.json'}: no such file" in err
    err = fail(capsys, ["evaluate", fitted, "--env", tmp_path / "env.py", "--params", TRUTH])
    assert "env.py: no such file" in err
    err = fail(capsys, ["evaluate", fitted, "--env", SYNTHETIC, "--params", tmp_path / "t.json"])
    assert "parameters file" in err and "no such file" in err
    # a result of another model: the message says which, and how to give it
    err = fail(capsys, ["evaluate", fitted, *base, "--model", DISCRETE])
    assert "fitted with model 'paper-synthetic'" in err and "--model" in err
    # a model whose spaces do not match the environment's
    other = tmp_path / "discrete.result.json"
    other.write_text(json.dumps({
        "model": {"name": "discrete-actions"},
        "states": [{"value": 1, "observation": {"loc": 0.0},
                    "policy": {"probs": [0.2, 0.3, 0.5]}}],
        "transition": {"probs": [[1.0]]}}))
    err = fail(capsys, ["evaluate", other, *base, "--model", DISCRETE])
    assert "does not match the environment 'paper-synthetic'" in err
    assert "action space is discrete(3), the environment's real" in err
    # an environment without actions or reward
    err = fail(capsys, ["evaluate", fitted, "--env", HMM, "--params", HMM_TRUTH])
    assert "declares no action space" in err and Path(HMM).name in err
    unrewarded = tmp_path / "unrewarded.py"
    unrewarded.write_text("\n".join(line for line in Path(SYNTHETIC).read_text().splitlines()
                                    if not line.startswith("model.reward(")))
    err = fail(capsys, ["evaluate", fitted, "--env", unrewarded, "--params", TRUTH,
                        "--model", SYNTHETIC])
    assert "unrewarded.py declares no reward expression" in err
    err = fail(capsys, ["evaluate", fitted, *base, "--agents", 0])
    assert "--agents 0" in err
    out = tmp_path / "missing" / "e.json"
    err = fail(capsys, ["evaluate", fitted, *base, "--json", out])
    assert "cannot be written" in err and not out.exists()


def test_api_errors():
    m = nearest_rank_model()
    with pytest.raises(fd.FabdslError, match="needs parameters"):
        fd.Agent(m)
    with pytest.raises(fd.FabdslError, match="carries its parameters"):
        fd.AgentBatch(_fake_result(m), NR_PARAMS)
    with pytest.raises(fd.FabdslError, match="n_agents must be"):
        fd.evaluate(NR_PARAMS, m, NR_PARAMS, n_agents=0, model=m)
    with pytest.raises(fd.FabdslError, match="observations need shape"):
        fd.AgentBatch(m, NR_PARAMS, n_agents=3).act(np.zeros(2))
    with pytest.raises(fd.FabdslError, match="no action"):
        fd.Agent(HMM, HMM_TRUTH)


def _fake_result(m):
    data = fd.simulate(m, NR_PARAMS, n=5, T=5, seed=0)
    return fd.fit(m, data, criterion="ml", max_states=2, restarts=1, max_iter=3)


def test_result_of_another_version_of_the_model_warns(fitted, tmp_path):
    obj = json.loads(Path(fitted).read_text())
    obj["model"]["source_hash"] = "0" * 64
    other = tmp_path / "other.json"
    other.write_text(json.dumps(obj))
    with pytest.warns(FabdslWarning, match="another version of model 'paper-synthetic'"):
        agent = fd.Agent(SYNTHETIC, other)
    assert agent.belief.shape == (3,)
