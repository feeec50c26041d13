"""The move operators of the model search, on a fit with a duplicated state."""

import json

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.engine.search import closest_pairs, delete, improve, merge

TRUTH = json.load(open("examples/gaussian_hmm.truth.json"))


def _duplicated_state_fit():
    """A converged ML fit at K = 4 on 3-state data: one true state is split in two."""
    model = fd.load_model("models/gaussian_hmm.py")
    data = fd.load_data(fd.simulate(model, TRUTH, n=30, T=40, seed=5), model)
    engine = Engine(model.bind(data), FitOptions(criterion="fic", merge=True, max_states=4))
    ml = Engine(engine.p, FitOptions(criterion="ml", max_states=4))
    state = ml.iterate(ml.start(np.random.default_rng(5)), 200)
    return engine, engine.iterate(state, 1)  # one FIC iteration: its criterion at K = 4


def test_merge_adds_posteriors_and_keeps_the_larger_state():
    engine, state = _duplicated_state_fit()
    k1, k2 = closest_pairs(engine, state, 1)[0]
    cand = merge(engine, state, k1, k2)
    occ = state.q.occupancy
    keep, gone = (k1, k2) if occ[k1] >= occ[k2] else (k2, k1)
    assert cand.K == state.K - 1
    assert state.states[keep] in cand.states and state.states[gone] not in cand.states
    pos = list(cand.states).index(state.states[keep])
    q, merged = engine.posterior_array(state.q), engine.posterior_array(cand.q)
    assert np.allclose(merged[..., pos], q[..., keep] + q[..., gone])
    assert np.allclose(merged.sum(-1)[engine.p.mask], 1.0)
    np.testing.assert_allclose(cand.q.occupancy, merged.sum(axis=(0, 1)), rtol=1e-12)


def test_delete_renormalises_over_the_others():
    engine, state = _duplicated_state_fit()
    cand = delete(engine, state, 0)
    assert cand.K == state.K - 1 and state.states[0] not in cand.states
    assert np.allclose(engine.posterior_array(cand.q).sum(-1)[engine.p.mask], 1.0)


def test_search_with_merges_reaches_three_states_and_each_move_raises_fic():
    engine, state = _duplicated_state_fit()
    final, moves = improve(engine, state)
    assert final.K == 3 and moves
    assert all(m["wfic_after"] > m["wfic_before"] for m in moves)
    assert final.wfic > state.wfic


def test_inner_moves_run_out_before_state_moves_are_screened_again(monkeypatch):
    """The order of `improve` on a scripted search: a state move whenever one helps;
    otherwise inner moves until none helps, then the state moves once more; the search
    ends where neither kind helps (and never screens inner moves twice on one state)."""
    from types import SimpleNamespace

    import fabdsl.engine.search as search

    # criterion gains each kind of move offers, by the number of moves made so far
    state_gains = {0: 5.0, 4: 2.0}  # a state move helps at the start and after 4 moves
    inner_gains = {1: 1.0, 2: 1.0, 3: 1.0, 5: 1.0}
    calls = []

    def fake_state(wfic, made):
        return SimpleNamespace(wfic=wfic, made=made, K=3, history=[])

    def candidates(kind, gains):
        def moves(engine, state):
            calls.append((kind, state.made))
            gain = gains.get(state.made)
            return [] if gain is None else [(kind, fake_state(state.wfic + gain,
                                                              state.made + 1))]
        return moves

    monkeypatch.setattr(search, "state_moves", candidates("state", state_gains))
    monkeypatch.setattr(search, "inner_moves", candidates("inner", inner_gains))
    monkeypatch.setattr(search, "_best_move", lambda runner, state, c: c[0] if c else None)
    engine = SimpleNamespace(iterate=lambda state, *a, **k: state,
                             opt=SimpleNamespace(max_iter=1))
    final, accepted = search.improve(engine, fake_state(0.0, 0), runner=object())
    assert [m["move"] for m in accepted] == ["state", "inner", "inner", "inner", "state",
                                             "inner"]
    assert final.wfic == 11.0
    assert calls == [("state", 0), ("state", 1), ("inner", 1), ("inner", 2), ("inner", 3),
                     ("inner", 4), ("state", 4), ("state", 5), ("inner", 5), ("inner", 6),
                     ("state", 6)]


def _scripted_candidates(n_steps: int, screen_min_steps: int):
    """`_best_move` on four scripted candidates whose criterion after `screen_iter`
    iterations ranks them in the opposite order of their converged criterion (the last
    one still shrinking at the screen); returns the label it accepts."""
    from types import SimpleNamespace

    import fabdsl.engine.search as search

    screened = {"a": -10.0, "b": -11.0, "c": -12.0, "d": -30.0}
    converged = {"a": -8.0, "b": -7.5, "c": -9.0, "d": -5.0}
    opt = SimpleNamespace(screen_iter=8, finalists=2, max_iter=300, tol=1e-7,
                          search_tol=1e-5, screen_min_steps=screen_min_steps)

    def iterate(state, max_iter, tag="", tol=None):
        table = screened if max_iter == opt.screen_iter and tol is None else converged
        return SimpleNamespace(label=state.label, wfic=table[state.label])

    engine = SimpleNamespace(opt=opt, n_steps=n_steps, iterate=iterate)
    runner = SimpleNamespace(engine=engine,
                             map=lambda fn, tasks: [fn(engine, *args) for args in tasks])
    start = SimpleNamespace(wfic=-20.0)
    candidates = [(label, SimpleNamespace(label=label)) for label in screened]
    label, best = search._best_move(runner, start, candidates)
    return label


def test_small_data_run_every_candidate_to_convergence():
    """Below `screen_min_steps` the candidate that screens last but converges best is
    accepted; above it the two best-screened finalists decide (docs/algorithm.md)."""
    assert _scripted_candidates(n_steps=200, screen_min_steps=1000) == "d"
    assert _scripted_candidates(n_steps=5000, screen_min_steps=1000) == "b"
    assert _scripted_candidates(n_steps=200, screen_min_steps=0) == "b"


def test_small_gaussian_hmm_reaches_the_three_state_optimum():
    """The data set of the small-data benchmark (3-state Gaussian HMM, 10 x 20 steps,
    seed 4 of `benchmarks/small_data.py`) on which the screened search stopped at a
    4-state model, FIC -350.98, below the 3-state optimum every fresh fit reaches."""
    trans = np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.15, 0.15, 0.7]])
    start = np.array([0.5, 0.3, 0.2])
    rng = np.random.default_rng([4, 200, 0])
    s = np.empty((10, 20), dtype=int)
    s[:, 0] = (rng.random(10)[:, None] > np.cumsum(start)).sum(axis=1)
    for t in range(1, 20):
        s[:, t] = np.minimum((rng.random(10)[:, None] > np.cumsum(trans, axis=1)[s[:, t - 1]])
                             .sum(axis=1), 2)
    x = rng.normal(np.take([-2.0, 0.0, 2.5], s), np.take([0.5, 0.7, 0.6], s))
    model = "models/gaussian_hmm.py"
    fits = {m: fd.fit(model, {"observations": x}, criterion="fic", max_states=6, restarts=3,
                      seed=4, screen_min_steps=m)
            for m in (FitOptions.screen_min_steps, 0)}
    fresh = fd.fit(model, {"observations": x}, criterion="fic", max_states=3, restarts=3,
                   seed=0, moves=False)
    assert fits[0].n_states == 4 and fits[0].wfic < fresh.wfic - 1.0  # the screened miss
    assert fits[FitOptions.screen_min_steps].n_states == 3
    assert fits[FitOptions.screen_min_steps].wfic == pytest.approx(fresh.wfic, abs=1e-3)
