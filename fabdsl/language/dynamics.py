"""Declarations of the hidden-state dynamics: transition families and initial distributions."""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp


@dataclass(frozen=True)
class Tabular:
    """One probability row per from-state (K - 1 free parameters each, penalised with the
    state's departures); with ``by_action=True`` one row per from-state and discrete action."""

    by_action: bool = False

    def describe(self) -> str:
        return "tabular" + (" by action" if self.by_action else "")


@dataclass(frozen=True)
class NearestRank:
    """p(s | s', a') = lambda_j where s is the j-th nearest state value to `target`.

    `target` is an expression of the previous state's value and action (the paper's
    ``s + a``); ties go to the smaller value. One simplex of K entries is shared by all
    states: K - 1 global parameters.
    """

    target: sp.Expr

    def describe(self) -> str:
        return f"nearest-rank(target={self.target})"


@dataclass(frozen=True)
class Uniform:
    """Initial state uniform over the surviving states; nothing to fit."""

    def describe(self) -> str:
        return "uniform"


@dataclass(frozen=True)
class FixedInitial:
    """Initial probabilities given per state (renormalised over survivors after pruning)."""

    probs: tuple[float, ...]

    def describe(self) -> str:
        return f"fixed{tuple(self.probs)}"


@dataclass(frozen=True)
class Stationary:
    """Initial probabilities equal to the stationary distribution of the transition
    matrix, pi = pi A: no parameters of their own (a time-homogeneous `Tabular()`
    transition)."""

    def describe(self) -> str:
        return "stationary"


@dataclass(frozen=True)
class Learned:
    """Initial probabilities learned: a simplex of K entries, K - 1 global parameters
    explaining the n first steps."""

    def describe(self) -> str:
        return "learned"


@dataclass(frozen=True)
class Softmax:
    """A multinomial-logit transition driven by inputs and actions (an IOHMM):

        p(s_t = j | s_{t-1} = i, z_t) = exp(w_ij . z_t) / sum_l exp(w_il . z_t),

    with z_t = (1, features evaluated at step t) and w_ii = 0 (staying is the reference).
    `features` are expressions of declared inputs (their value at the step entered, t) and
    of the action symbols (the previous step's action, a_{t-1}, as for `Tabular` and
    `NearestRank`). Each from-state has (K - 1)(1 + len(features)) free coefficients,
    penalised with its departures like a tabular row.
    """

    features: tuple = ()

    def __post_init__(self):
        feats = self.features
        if not isinstance(feats, (list, tuple)):
            feats = (feats,)
        object.__setattr__(self, "features", tuple(sp.sympify(f) for f in feats))

    def describe(self) -> str:
        names = ", ".join(map(str, self.features)) or "intercept only"
        return f"softmax(features=[{names}])"


# the state values a user-declared transition's log-score is written in
s_prev = sp.Symbol("s_prev", real=True)
s_next = sp.Symbol("s_next", real=True)


@dataclass(frozen=True)
class LogScore:
    """A user-declared transition by its (unnormalised) log-probability:

        p(s_t = j | s_{t-1} = i) = exp(score(v_i, v_j)) / sum_l exp(score(v_i, v_l)),

    `score` an expression of `fd.s_prev` and `fd.s_next` (the two states' values), of
    declared inputs (at step t) and the action (at t - 1), and of `fd.coef` coefficients.
    The coefficients are global (the state values carry the dependence on the states):
    one penalty group of their count, with the number of transitions.
    """

    score: sp.Expr

    def __post_init__(self):
        object.__setattr__(self, "score", sp.sympify(self.score))

    def describe(self) -> str:
        return f"log-score({self.score})"
