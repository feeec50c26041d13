"""Model search: FAB paths over restarts, then greedy delete and merge moves (spec §4).

Shrinkage alone stalls at too many states on the paper's own example; a move removes a
state (or fuses two), reruns the iteration and is kept only if the exact criterion rises.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from .fabps import Engine, PathState
from .parallel import Runner


@dataclass
class SearchOutcome:
    best: PathState
    restarts: list = field(default_factory=list)  # final criterion of each restart
    moves: list = field(default_factory=list)  # accepted moves of the best restart


def run_search(engine: Engine) -> SearchOutcome:
    """Best of the engine's `restarts` seeded FAB paths, each improved by moves.

    With ``options.jobs`` > 1 the restarts run in parallel when there are several, and
    otherwise the move candidates of each search round do; the outcome is the serial one.
    """
    options = engine.opt
    seeds = np.random.SeedSequence(options.seed).spawn(max(1, options.restarts))
    # BLAS threads never pay on K x K matrices, and idle OpenBLAS threads spin: measured,
    # they made L-BFGS M-steps 10 times and the compiled kernel 2 times slower when the
    # cores were shared
    with threadpool_limits(1, user_api="blas"), Runner(engine, options.jobs) as runner:
        if len(seeds) > 1:
            paths = runner.map(run_restart, [(r, seed, None) for r, seed in enumerate(seeds)])
        else:
            paths = [run_restart(engine, 0, seeds[0], runner)]
    best, finals, best_moves = None, [], []
    for r, (state, moves) in enumerate(paths):
        finals.append({"restart": r, "wfic": state.wfic, "n_states": state.K})
        if best is None or state.wfic > best.wfic:
            best, best_moves = state, moves
    return SearchOutcome(best, finals, best_moves)


def run_restart(engine: Engine, r: int, seed: np.random.SeedSequence,
                runner: Runner | None = None) -> tuple[PathState, list]:
    """One restart: its seeded start, the FAB path, then the moves.

    With moves, the path runs to the search tolerance, like every move candidate, and the
    state the search keeps is then finished at the fit's: the path's slow tail (a third of
    its iterations on the paper's example) is not spent on a state a move may replace.
    """
    rng = np.random.default_rng(seed)
    searching = engine.opt.moves and engine.penalised
    tol = max(engine.opt.tol, engine.opt.search_tol) if searching else None
    state = engine.iterate(engine.start(rng, r), engine.opt.max_iter, tag=f"restart {r}",
                           tol=tol)
    moves = []
    if searching:
        state, moves = improve(engine, state, runner)
        if not moves:  # `improve` polishes what a move changed
            state = engine.iterate(state, engine.opt.max_iter, tag="polish")
    return state, moves


def improve(engine: Engine, state: PathState,
            runner: Runner | None = None) -> tuple[PathState, list]:
    """Greedy moves until no candidate raises the criterion.

    State moves are tried first. Moves inside states (mixture components) come only when
    no state move helps, and then run until none helps before the state moves are screened
    again: a component move rarely decides whether a state should exist, and re-screening
    every state after each one cost two thirds of the paper's mixture search. The search
    ends, as before, where neither kind of move raises the criterion.
    """
    runner = runner or Runner(engine)
    accepted = []

    def accept(moved):
        nonlocal state
        label, best = moved
        move = {"event": "move", "move": label, "wfic_before": state.wfic,
                "wfic_after": best.wfic, "n_states": best.K}
        best.history.append(move)
        accepted.append(move)
        state = best

    inner_done = False  # inner moves exhausted on the current state
    while True:
        moved = _best_move(runner, state, state_moves(engine, state))
        if moved is not None:
            accept(moved)
            inner_done = False
            continue
        if inner_done:
            break
        inner_done = True
        moved = _best_move(runner, state, inner_moves(engine, state))
        if moved is None:
            break
        while moved is not None:
            accept(moved)
            moved = _best_move(runner, state, inner_moves(engine, state))
    if accepted:  # finalists stopped at the search tolerance: finish at the fit's
        state = engine.iterate(state, engine.opt.max_iter, tag="polish")
    return state, accepted


def _iterate(engine: Engine, state: PathState, max_iter: int, tag: str, tol: float | None):
    return engine.iterate(state, max_iter, tag=tag, tol=tol)


def _best_move(runner: Runner, state: PathState, candidates):
    """Screen the candidates, run the best to convergence; the best if it beats `state`.

    On data of fewer than ``screen_min_steps`` steps every candidate runs to convergence
    instead: screening only saves time, and there it misranks (a candidate still shrinking
    after `screen_iter` iterations can rank last and converge best)."""
    if not candidates:
        return None
    engine = runner.engine
    opt = engine.opt
    if engine.n_steps < opt.screen_min_steps:
        top = list(candidates)
    else:
        labels = [label for label, _ in candidates]
        runs = runner.map(_iterate, [(c, opt.screen_iter, label, None)
                                     for label, c in candidates])
        screened = sorted(zip(labels, runs, strict=True), key=lambda lc: lc[1].wfic,
                          reverse=True)
        top = screened[: opt.finalists]
    tol = max(opt.tol, opt.search_tol)
    runs = runner.map(_iterate, [(c, opt.max_iter, label, tol) for label, c in top])
    label, best = max(zip([lc[0] for lc in top], runs, strict=True), key=lambda lc: lc[1].wfic)
    if not best.wfic > state.wfic + 1e-9 * abs(state.wfic):
        return None
    return label, best


def state_moves(engine: Engine, state: PathState) -> list[tuple[str, PathState]]:
    """Deleting each state, and (with the `merge` option) fusing the closest pairs."""
    if state.K < 2:
        return []
    values = engine.p.values[state.states]
    candidates = [(f"delete state {values[k]:g}", delete(engine, state, k))
                  for k in range(state.K)]
    if engine.opt.merge:
        for k1, k2 in closest_pairs(engine, state, engine.opt.finalists + 1):
            cand = merge(engine, state, k1, k2)
            kept = next(v for v in values[[k1, k2]] if v in engine.p.values[cand.states])
            label = f"merge states {values[k1]:g}+{values[k2]:g} into {kept:g}"
            candidates.append((label, cand))
    return candidates


def inner_moves(engine: Engine, state: PathState) -> list[tuple[str, PathState]]:
    """Candidates the emissions propose inside states (a mixture's component merges and
    deletions), each a copy of `state` with that emission's parameters replaced."""
    out = []
    for label, i, new in engine.inner_moves(state):
        params = dict(state.params)
        params["emissions"] = list(state.params["emissions"])
        params["emissions"][i] = new
        out.append((label, PathState(state.states, params, state.q, None, -np.inf, False,
                                     state.n_iter, list(state.history))))
    return out


def delete(engine: Engine, state: PathState, k: int) -> PathState:
    keep = np.array([j for j in range(state.K) if j != k])
    return engine.restrict(state, keep)


def merge(engine: Engine, state: PathState, k1: int, k2: int) -> PathState:
    """Fuse k2 into k1 (the larger one keeps its value); emission parameters refitted."""
    occ = engine.occupancy(state.q)
    if occ[k2] > occ[k1]:  # the state with more data keeps its value
        k1, k2 = k2, k1
    keep = np.array([j for j in range(state.K) if j != k2])
    cand = engine.restrict(state, keep, engine.merged_posterior(state.q, k1, k2, keep),
                           normalised=True)
    w = engine.weights(cand.states, cand.q)
    refit = engine.mstep(cand.states, cand.q, w, None, cand.params)  # no E-step made cand.q
    cand.params["emissions"] = refit["emissions"]
    return cand


def closest_pairs(engine: Engine, state: PathState, m: int) -> list[tuple[int, int]]:
    """The m state pairs whose emission log-densities differ least where either is used."""
    gaps = engine.pair_gaps(state)
    scores = sorted((gaps[k1, k2], k1, k2)
                    for k1, k2 in itertools.combinations(range(state.K), 2))
    return [(k1, k2) for _, k1, k2 in scores[:m]]


__all__ = ["run_search", "run_restart", "improve", "state_moves", "inner_moves",
           "SearchOutcome"]
