"""Density families for observations and policies.

A family declares its parameters once, each with a constraint, and its log-density as a
sympy expression of one data value and those parameters. Everything else (free-parameter
counts, vectorised log-densities, M-steps) is derived by the compiler. The built-in
families below use exactly the mechanism available to users: subclass `Family`, fill in
`parameters` and `log_density`, optionally `sample`.
"""

from __future__ import annotations

import keyword
import re
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import sympy as sp

from ..errors import ModelError
from .constraints import Constraint, positive, real, simplex, unit_interval


@dataclass(frozen=True)
class Free:
    """A parameter estimated per hidden state, under `constraint` (the family's default if None)."""

    constraint: Constraint | None = None


@dataclass(frozen=True)
class Shared(Free):
    """A parameter tied across the hidden states: one value for all of them."""


def shared(constraint: Constraint | None = None) -> Shared:
    """Mark a family parameter as shared: one value for every hidden state (the one
    variance of a Markov-switching regression), estimated from all states' steps together
    and counted once, in the global penalty group.

    Parameters
    ----------
    constraint
        Overrides the family's declared constraint (`fd.positive`, ...).
    """
    if constraint is not None and not isinstance(constraint, Constraint):
        raise ModelError(f"fd.shared() takes a constraint such as fd.positive, got "
                         f"{constraint!r}")
    return Shared(constraint)


class Coefficient(sp.Symbol):
    """A free coefficient inside a parameter expression (``p=fd.sigmoid(b0 + b1*u)``):
    a real number estimated per hidden state, like a parameter left `free()`."""


def coef(names: str) -> Coefficient | tuple[Coefficient, ...]:
    """Declare free coefficients for parameter expressions of inputs.

    ``b0, b1 = fd.coef("b0 b1")`` gives two symbols; a family parameter bound to an
    expression of them and of declared inputs (``fd.Bernoulli(p=fd.sigmoid(b0 + b1*u))``)
    has each coefficient estimated per hidden state (one free parameter each in the
    penalty), by the weighted-ML M-step sympy derives: closed-form where it solves the
    stationary equations (a Normal whose loc is linear in the coefficients), else
    numerical with the gradient it derives.

    Parameters
    ----------
    names
        Names separated by spaces or commas; one name gives one symbol, several a tuple.
    """
    if not isinstance(names, str):
        raise ModelError(f"fd.coef takes names in a string, such as fd.coef('b0 b1'), got "
                         f"{names!r}")
    parts = [n for n in re.split(r"[\s,]+", names.strip()) if n]
    bad = [n for n in parts if not n.isidentifier() or keyword.iskeyword(n)]
    if not parts or bad:
        raise ModelError(f"fd.coef({names!r}): each coefficient needs a Python identifier "
                         f"as its name{'; not ' + ', '.join(map(repr, bad)) if bad else ''}")
    symbols = tuple(Coefficient(n, real=True) for n in parts)
    return symbols[0] if len(symbols) == 1 else symbols


def sigmoid(z) -> sp.Expr:
    """The logistic function 1 / (1 + exp(-z)), a link from a linear predictor to (0, 1)."""
    return 1 / (1 + sp.exp(-sp.sympify(z)))


def exp(z) -> sp.Expr:
    """exp(z), a link from a linear predictor to the positive reals (sympy's exp)."""
    return sp.exp(sp.sympify(z))


def free(constraint: Constraint | None = None) -> Free:
    """Mark a family parameter as free: one value per hidden state, fitted by the M-step.

    Parameters
    ----------
    constraint
        Overrides the family's declared constraint (`fd.real`, `fd.positive`, `fd.simplex`, ...).
    """
    if constraint is not None and not isinstance(constraint, Constraint):
        raise TypeError(f"free() takes a constraint such as fd.positive, got {constraint!r}")
    return Free(constraint)


class Family:
    """Base class of observation and policy families.

    Subclasses set

    * ``parameters``: name -> default `Constraint`, in the order of `log_density`'s arguments;
    * ``log_density(self, x, **params)``: a sympy expression, x a scalar data symbol, a vector
      parameter given as a list of symbols;
    * optionally ``param_size(name, space)`` for vector parameters (None means scalar),
      ``sample(rng, **params)`` for `fabdsl simulate`, ``support`` ("real", "discrete" or None
      for either) and ``elementwise`` (apply per entry of a vector space).

    Instances bind each parameter to a number, a sympy expression of the state's value
    (``loc=s``), or `free()`; an unbound parameter is free under its declared constraint.
    """

    parameters: ClassVar[dict[str, Constraint]] = {}
    elementwise: ClassVar[bool] = True
    support: ClassVar[str | None] = "real"
    # the data values the density is defined on, checked when data are loaded:
    # None (any), "positive" (> 0), "counts" (0, 1, 2, ...) or "binary" (0 or 1)
    domain: ClassVar[str | None] = None

    def __init__(self, **bindings):
        if not isinstance(self.parameters, dict):  # a declaration check: the class itself
            raise ModelError(
                f"{type(self).__name__}.parameters must be a dict from parameter name to "
                f"constraint, such as {{'loc': fd.real, 'scale': fd.positive}}; got "
                f"{type(self.parameters).__name__} {self.parameters!r:.80}"
            )
        unknown = sorted(set(bindings) - set(self.parameters))
        if unknown:
            raise TypeError(
                f"{type(self).__name__} has no parameter {', '.join(map(repr, unknown))}; "
                f"its parameters are {', '.join(self.parameters) or 'none'}"
            )
        self.bindings = {name: bindings.get(name, Free()) for name in self.parameters}

    @property
    def name(self) -> str:
        return type(self).__name__

    def param_size(self, name: str, space) -> int | None:
        """Entries of parameter `name` for data in `space`; None for a scalar."""
        return None

    def log_density(self, x: sp.Symbol, **params) -> sp.Expr:
        raise NotImplementedError(f"{self.name} does not define log_density")

    def sample(self, rng: np.random.Generator, **params) -> np.ndarray:
        raise NotImplementedError(f"{self.name} has no sampler; fabdsl simulate needs one")

    def has_sampler(self) -> bool:
        return type(self).sample is not Family.sample

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={_show(v)}" for k, v in self.bindings.items())
        return f"{self.name}({args})"


def _show(value) -> str:
    if isinstance(value, Shared):
        return f"shared({value.constraint or ''})"
    if isinstance(value, Free):
        return f"free({value.constraint or ''})"
    return str(value)


class Normal(Family):
    """Gaussian density N(x | loc, scale²)."""

    parameters = {"loc": real, "scale": positive}

    def log_density(self, x, loc, scale):
        return -sp.log(scale) - sp.log(2 * sp.pi) / 2 - (x - loc) ** 2 / (2 * scale**2)

    def sample(self, rng, loc, scale):
        return rng.normal(loc, scale)


class Laplace(Family):
    """Laplace density exp(-|x - loc| / scale) / (2 scale)."""

    parameters = {"loc": real, "scale": positive}

    def log_density(self, x, loc, scale):
        return -sp.log(2 * scale) - sp.Abs(x - loc) / scale

    def sample(self, rng, loc, scale):
        return rng.laplace(loc, scale)


class Poisson(Family):
    """Poisson counts: P(x) = rate^x exp(-rate) / x!, x = 0, 1, 2, ... (on `fd.Real()`,
    whose values must then be counts)."""

    parameters = {"rate": positive}
    support = None
    domain = "counts"

    def log_density(self, x, rate):
        return x * sp.log(rate) - rate - sp.loggamma(x + 1)

    def sample(self, rng, rate):
        return rng.poisson(rate).astype(float)


class Bernoulli(Family):
    """A 0/1 flag on `fd.Discrete(2)` (or `fd.Real()` holding 0 and 1):
    P(x = 1) = p, P(x = 0) = 1 - p."""

    parameters = {"p": unit_interval}
    support = None
    domain = "binary"

    def log_density(self, x, p):
        return x * sp.log(p) + (1 - x) * sp.log(1 - p)

    def sample(self, rng, p):
        return (rng.random(np.shape(p)) < p).astype(float)


class Gamma(Family):
    """Gamma density with shape a and rate b on positive reals:
    b^a x^(a-1) exp(-b x) / Gamma(a)."""

    parameters = {"shape": positive, "rate": positive}
    domain = "positive"

    def log_density(self, x, shape, rate):
        return (shape * sp.log(rate) + (shape - 1) * sp.log(x) - rate * x
                - sp.loggamma(shape))

    def sample(self, rng, shape, rate):
        return rng.gamma(shape, 1.0 / np.asarray(rate))


class LogNormal(Family):
    """Log-normal density on positive reals: log x ~ N(loc, scale^2)."""

    parameters = {"loc": real, "scale": positive}
    domain = "positive"

    def log_density(self, x, loc, scale):
        return (-sp.log(x) - sp.log(scale) - sp.log(2 * sp.pi) / 2
                - (sp.log(x) - loc) ** 2 / (2 * scale**2))

    def sample(self, rng, loc, scale):
        return rng.lognormal(loc, scale)


class Categorical(Family):
    """Categorical distribution on a `Discrete(n)` space: P(x = c) = probs[c]."""

    parameters = {"probs": simplex}
    elementwise = False
    support = "discrete"

    def param_size(self, name, space):
        return space.n

    def log_density(self, x, probs):
        return sum(
            sp.log(p) * sp.Piecewise((1, sp.Eq(x, c)), (0, True)) for c, p in enumerate(probs)
        )

    def sample(self, rng, probs):
        probs = np.atleast_2d(probs)
        u = rng.random(probs.shape[0])
        return (u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1).clip(0, probs.shape[1] - 1)


class CategoricalLogits(Family):
    """Categorical distribution on `Discrete(n)` through logits against category 0:
    P(x = c) = exp(eta_c) / sum_j exp(eta_j) with eta_0 = 0 and ``logits`` = (eta_1, ...,
    eta_{n-1}). Bind the logits to expressions of inputs and `fd.coef` coefficients for a
    multinomial-logit (GLM) emission or policy; left free it is a reparametrised
    `Categorical` (n - 1 free values per state)."""

    parameters = {"logits": real}
    elementwise = False
    support = "discrete"

    def param_size(self, name, space):
        return space.n - 1

    def log_density(self, x, logits):
        # the plain form; the compiler evaluates its log-sum-exp with the largest logit
        # factored out (compiler/family.py, _stable_log_sum_exp), as logits beyond 709
        # overflow exp and a separable data set drives them there
        eta = [sp.Integer(0), *logits]
        chosen = sum(e * sp.Piecewise((1, sp.Eq(x, c)), (0, True)) for c, e in enumerate(eta))
        return chosen - sp.log(sum(sp.exp(e) for e in eta))

    def sample(self, rng, logits):
        logits = np.atleast_2d(logits)
        eta = np.concatenate([np.zeros((logits.shape[0], 1)), logits], axis=1)
        eta = eta - eta.max(axis=1, keepdims=True)
        probs = np.exp(eta) / np.exp(eta).sum(axis=1, keepdims=True)
        u = rng.random(probs.shape[0])
        return (u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1).clip(0, probs.shape[1] - 1)
