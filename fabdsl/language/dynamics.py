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
class Learned:
    """Initial probabilities learned: a simplex of K entries, K - 1 global parameters
    explaining the n first steps."""

    def describe(self) -> str:
        return "learned"
