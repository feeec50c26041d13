"""Spec §4 guarantee: with fixed weights and no shrinkage the criterion never decreases.

Data are simulated from a paper-synthetic-like POMDP (spec §6: values 1..3, N(o; s, 1),
Gaussian policies (0.5, 1), (1.5, 1.5), (1, 0.5), reward (-s² - a² + 10)/10, β = 0.9)
with n·T ≈ 600 and unequal lengths; fits start at K = 4.
"""

from __future__ import annotations

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.engine.search import improve
from fabdsl.io.data import dataset_from_arrays
from fabdsl.io.params import params_from_json
from fabdsl.simulate import simulate

N_SEQ, T = 22, 30
POLICY = [(0.5, 1.0), (1.5, 1.5), (1.0, 0.5)]
N_ITER = 40


def declare(reward, transition="nearest", free_obs=False, learned_initial=False):
    """The synthetic model at K max 4.

    reward: ``"paper"`` for the expression (-s² - a² + 10)/10, ``"action"`` for the
    state-free -a²/10 + 1, or ``"recorded"``.
    """
    m = fd.Model("synthetic", states=fd.States(max=4), discount=0.9)
    s = m.state
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=s, scale=fd.free(fd.positive) if free_obs else 1))
    m.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.transition(fd.NearestRank(target=s + a) if transition == "nearest" else fd.Tabular())
    if learned_initial:
        m.initial(fd.Learned())
    if reward == "paper":
        m.reward((-s**2 - a**2 + 10) / 10)
    elif reward == "action":
        m.reward(-(a**2) / 10 + 1)
    else:
        m.reward(reward)
    return compile_model(m)


def simulated(transition="nearest", free_obs=False, seed=0):
    """Arrays of the data contract from the true 3-state model, rewards recorded."""
    sim = declare("paper", transition, free_obs)
    rows = [{"value": v, "policy": {"loc": loc, "scale": sd},
             "observation": {"scale": 0.8} if free_obs else {}}
            for v, (loc, sd) in zip([1, 2, 3], POLICY, strict=True)]
    if transition == "nearest":
        trans = {"probs": [0.6, 0.3, 0.1]}
    else:
        trans = {"probs": [[0.7, 0.2, 0.1], [0.15, 0.7, 0.15], [0.1, 0.2, 0.7]]}
    states, params = params_from_json(sim, {"states": rows, "transition": trans}, "truth")
    rng = np.random.default_rng(seed)
    out = simulate(sim, states, params, N_SEQ, T, rng, record_rewards=True)
    lengths = rng.integers(T // 2, T + 1, size=N_SEQ)
    lengths[0] = T
    out["lengths"] = lengths
    for key in ("observations", "actions", "rewards"):
        out[key] = np.where(np.arange(T)[None, :] < lengths[:, None], out[key], 0.0)
    return out


def engine_for(reward, criterion, transition="nearest", free_obs=False, learned=False, seed=0,
               init="kmeans"):
    cm = declare(reward, transition, free_obs, learned)
    arrays = simulated(transition, free_obs, seed)
    keys = ["observations", "actions", "lengths"] + (["rewards"] if reward == "recorded" else [])
    data = dataset_from_arrays(cm, {k: arrays[k] for k in keys})
    opts = FitOptions(criterion=criterion, shrink_threshold=0.0, tol=0.0, seed=seed, init=init)
    return Engine(cm.bind(data), opts)


def wfic_trace(state):
    return np.array([h["wfic"] for h in state.history if "wfic" in h])


def assert_non_decreasing(trace, rel=1e-9):
    """Each value at least the previous one, up to `rel` relative."""
    assert len(trace) >= 2 and np.all(np.isfinite(trace))
    drops = (trace[:-1] - trace[1:]) / np.abs(trace[:-1])
    worst = int(np.argmax(drops))
    assert drops[worst] <= rel, (
        f"criterion fell by {drops[worst]:.3g} (relative) at iteration {worst + 2}: "
        f"{trace[worst]!r} -> {trace[worst + 1]!r}"
    )


def fic_path(model, arrays, iterations: int):
    """`iterations` FIC iterations of `model` on `arrays` at a fixed state set (no
    shrinkage, no early stop) from a seeded start: the path the monotonicity tests read."""
    engine = Engine(model.bind(dataset_from_arrays(model, arrays)),
                    FitOptions(criterion="fic", shrink_threshold=0.0, tol=0.0, seed=0))
    return engine.iterate(engine.start(np.random.default_rng(0)), iterations)


def assert_rising_path(state, iterations: int):
    """The path ran all its iterations, never lowered the criterion, and raised it."""
    trace = wfic_trace(state)
    assert len(trace) == iterations
    assert_non_decreasing(trace)
    assert trace[-1] - trace[0] > 1e-6 * abs(trace[0])


CONFIGS = [
    # (reward, criterion, transition, free observation scale, learned initial, init)
    ("recorded", "wfic", "nearest", False, False, "kmeans"),
    ("recorded", "wfic", "nearest", False, False, "random"),
    ("action", "wfic", "nearest", False, False, "kmeans"),  # state-free reward: fixed weights
    ("paper", "fic", "nearest", False, False, "kmeans"),
    ("paper", "ml", "nearest", False, False, "kmeans"),
    ("recorded", "wfic", "tabular", True, True, "kmeans"),
    ("paper", "fic", "tabular", True, True, "random"),
    ("paper", "ml", "tabular", True, True, "kmeans"),
]


@pytest.mark.parametrize("case", range(len(CONFIGS)))
def test_criterion_never_decreases(case):
    """40 iterations from engine.start: the wFIC (FIC, ML) trace is non-decreasing."""
    reward, criterion, transition, free_obs, learned, init = CONFIGS[case]
    engine = engine_for(reward, criterion, transition, free_obs, learned, seed=case, init=init)
    state = engine.iterate(engine.start(np.random.default_rng(case)), N_ITER)
    assert not any("event" in h for h in state.history)  # no shrinkage happened
    assert state.K == 4
    trace = wfic_trace(state)
    assert len(trace) == N_ITER
    assert_non_decreasing(trace)
    # the path moved: a trace that is flat from the start would test nothing
    assert trace[-1] - trace[0] > 1e-6 * abs(trace[0])
    assert state.wfic == trace[-1]


def test_weights_are_fixed_along_the_path():
    """Recorded rewards: the weights do not depend on q (the premise of the guarantee)."""
    engine = engine_for("recorded", "wfic")
    state = engine.start(np.random.default_rng(1))
    w0 = engine.weights(state.states, state.q).parts[0].copy()
    state = engine.iterate(state, 5)
    np.testing.assert_array_equal(engine.weights(state.states, state.q).parts[0], w0)
    assert np.ptp(w0[engine.p.mask]) > 0


def test_accepted_moves_raise_the_criterion():
    """Delete and merge moves of search.improve: each accepted one raises wFIC, and the
    record agrees with the criterion trace and the returned state."""
    cm = declare("paper")
    arrays = simulated(seed=3)
    data = dataset_from_arrays(cm, {k: arrays[k] for k in ("observations", "actions", "lengths")})
    engine = Engine(cm.bind(data), FitOptions(criterion="wfic", seed=3, max_iter=150))
    state = engine.iterate(engine.start(np.random.default_rng(3)), 150)
    before = state.wfic
    final, moves = improve(engine, state)
    recorded = [h for h in final.history if h.get("event") == "move"]
    assert recorded == moves
    assert moves, "from K = 4 on 3-state data at least one move should be accepted"
    for move in moves:
        assert np.isfinite(move["wfic_before"]) and np.isfinite(move["wfic_after"])
        assert move["wfic_after"] > move["wfic_before"]
    assert moves[0]["wfic_before"] == before
    for prev, nxt in zip(moves, moves[1:], strict=False):
        assert nxt["wfic_before"] == prev["wfic_after"]
    # After the last move the kept state is polished from the search tolerance to the fit's.
    assert moves[-1]["wfic_after"] > before
    assert final.wfic == pytest.approx(moves[-1]["wfic_after"], rel=1e-4)
    assert final.wfic == [h["wfic"] for h in final.history if "wfic" in h][-1]
    assert final.K == moves[-1]["n_states"] < state.K
