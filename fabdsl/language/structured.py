"""Families whose complexity FABPS chooses per state (spec §4b).

`Mixture` nests a component index inside each hidden state: at most `max_components`
copies of a component family, with mixture weights per state; FAB shrinkage and
component merge/delete moves choose J_k. `LinearGaussian` regresses the action (or
observation) on declared features, N(x | beta_k . phi, sigma_k^2), and chooses each
state's feature subset by the l0 penalty of eq. 14.
"""

from __future__ import annotations

from collections.abc import Sequence

import sympy as sp

from ..errors import ModelError
from .families import Family, Free

SELECTIONS = ("auto", "exhaustive", "greedy", "none")


class Structured:
    """Base of the families whose per-state complexity is selected by the criterion."""

    @property
    def name(self) -> str:
        return type(self).__name__


class Mixture(Structured):
    """At most `max_components` components of `component` in each hidden state.

    Parameters
    ----------
    component
        A family with at least one free parameter, such as
        ``fd.Normal(loc=fd.free(), scale=fd.free(fd.positive))``; each (state, component)
        pair has its own free parameters.
    max_components
        J_max, where the search starts; FAB shrinkage and component moves bring each
        state's J_k down.
    min_weight
        Shrinkage also removes a component whose weight within its state falls below this
        (besides the engine's threshold on its occupancy). A component of a few steps with
        a collapsing scale is a likelihood spike, not an asymptotic fit: measured on
        one-Gaussian-per-state data, a 3-step component at scale 0.03 survived without it.
    """

    def __init__(self, component: Family, max_components: int = 5, min_weight: float = 0.02):
        if not isinstance(component, Family):
            raise ModelError(
                f"Mixture(component=...) takes a family such as fd.Normal(loc=fd.free(), "
                f"scale=fd.free(fd.positive)), got {component!r}"
            )
        if not any(isinstance(b, Free) for b in component.bindings.values()):
            raise ModelError(
                f"Mixture of {component!r}: the component family has no free parameter, so "
                f"every component would be the same density"
            )
        if not isinstance(max_components, int) or isinstance(max_components, bool) \
                or max_components < 1:
            raise ModelError(
                f"Mixture(max_components={max_components!r}): expected an integer of at least 1"
            )
        if not 0 <= min_weight < 1:
            raise ModelError(f"Mixture(min_weight={min_weight!r}): expected 0 <= min_weight < 1")
        self.component = component
        self.max_components = max_components
        self.min_weight = float(min_weight)

    def __repr__(self) -> str:
        return f"Mixture({self.component!r}, max_components={self.max_components})"


class LinearGaussian(Structured):
    """x ~ N(beta_k . phi + intercept_k, sigma_k^2), with phi a selected subset of `features`.

    Parameters
    ----------
    features
        Candidate features: sympy expressions of the observation (``o``, ``o**2``) and of
        the data file's extra columns (``model.features(...)``, key ``features``). The
        current step's values are used.
    intercept
        Include a per-state intercept, always (it is not subject to selection).
    select
        How each state's subset is chosen by maximising its weighted log-likelihood minus
        (D / 2) log W_k: ``exhaustive`` (every subset), ``greedy`` (stepwise forward-backward
        search), ``auto`` (exhaustive up to `max_exhaustive` candidates, greedy beyond) or
        ``none`` (all features, no selection).
    max_exhaustive
        The largest number of candidates ``auto`` searches exhaustively (2^F subsets).
    """

    def __init__(self, features: Sequence, intercept: bool = True, select: str = "auto",
                 max_exhaustive: int = 10):
        if isinstance(features, (str, bytes)) or not isinstance(features, Sequence):
            raise ModelError(
                f"LinearGaussian(features=...) takes a list of expressions such as [o, o**2], "
                f"got {features!r}"
            )
        exprs = []
        for f in features:
            try:
                e = sp.sympify(f)
            except (sp.SympifyError, TypeError):
                raise ModelError(f"LinearGaussian: feature {f!r} is not an expression") from None
            if not isinstance(e, sp.Expr) or not e.free_symbols:
                raise ModelError(
                    f"LinearGaussian: feature {f!r} must be an expression of the observation or "
                    f"of declared feature columns (a constant is the intercept)"
                )
            exprs.append(e)
        if not exprs:
            raise ModelError("LinearGaussian(features=[]) needs at least one candidate feature")
        if len(set(exprs)) != len(exprs):
            raise ModelError(f"LinearGaussian: features {exprs} repeat an expression")
        if select not in SELECTIONS:
            raise ModelError(f"LinearGaussian(select={select!r}): expected one of {SELECTIONS}")
        self.features = exprs
        self.intercept = bool(intercept)
        self.select = select
        self.max_exhaustive = int(max_exhaustive)

    def __repr__(self) -> str:
        feats = ", ".join(map(str, self.features))
        return f"LinearGaussian(features=[{feats}], select={self.select!r})"


class MultivariateNormal(Structured):
    """A Normal with full covariance on `fd.Real(d)`: a mean vector and a d x d covariance
    per state, D = d + d (d + 1) / 2 free parameters, closed-form M-step (the weighted
    mean and covariance)."""

    def __repr__(self) -> str:
        return "MultivariateNormal(loc=free(), cov=free())"


class Multinomial(Structured):
    """Counts of d categories per step on `fd.Real(d)`, the total varying from step to step:
    P(x) = n! / prod x_j! prod p_j^x_j with n = sum x_j, a simplex p per state (d - 1 free
    parameters), closed-form M-step (the weighted shares of the counts).

    Parameters
    ----------
    trials
        The total per step that `fabdsl simulate` draws (fitting reads each step's total
        from the data and needs none).
    """

    domain = "counts"

    def __init__(self, trials: int | None = None):
        if trials is not None and not (isinstance(trials, int) and trials >= 1):
            raise ModelError(f"Multinomial(trials=...) takes an integer of at least 1, "
                             f"got {trials!r}")
        self.trials = trials

    def __repr__(self) -> str:
        extra = "" if self.trials is None else f", trials={self.trials}"
        return f"Multinomial(probs=free(){extra})"
