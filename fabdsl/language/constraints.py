"""Parameter constraints: what values are allowed, how many of them are free, and the
bijection to unconstrained coordinates used by numerical M-steps.

A constraint is declared once per family parameter (the NumPyro way); the compiler derives
the free-parameter counts of the wFIC penalties from these declarations, never by hand.
"""

from __future__ import annotations

import numpy as np
import sympy as sp


class Constraint:
    """Base class of the constraint singletons `real`, `positive`, `unit_interval`, `simplex`."""

    name: str = "constraint"
    vector_only: bool = False  # a simplex needs a vector of entries
    scalar_only: bool = False

    def free_size(self, size: int | sp.Expr) -> sp.Expr:
        """Number of free coordinates of a parameter with `size` entries."""
        return sp.sympify(size)

    def feasible(self, value: np.ndarray) -> np.ndarray:
        """Boolean per leading index: does the value satisfy the constraint?"""
        raise NotImplementedError

    def project(self, value: np.ndarray, floor: float) -> np.ndarray:
        """Nearest admissible value, used to keep degenerate fits finite."""
        return value

    def to_unconstrained(self, value: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def from_unconstrained(self, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def pullback(self, value: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """Gradient with respect to the unconstrained coordinates, given d/d value."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return self.name


class _Real(Constraint):
    name = "real"

    def feasible(self, value):
        return np.isfinite(value)

    def to_unconstrained(self, value):
        return np.asarray(value, dtype=float)

    def from_unconstrained(self, u):
        return u

    def pullback(self, value, grad):
        return grad


class _Positive(Constraint):
    name = "positive"

    def feasible(self, value):
        return np.isfinite(value) & (value > 0)

    def project(self, value, floor):
        value = np.where(np.isfinite(value), value, floor)
        return np.maximum(value, floor)

    def to_unconstrained(self, value):
        return np.log(value)

    def from_unconstrained(self, u):
        return np.exp(np.clip(u, -700, 700))

    def pullback(self, value, grad):
        return grad * value


class _UnitInterval(Constraint):
    name = "unit_interval"

    def feasible(self, value):
        return np.isfinite(value) & (value > 0) & (value < 1)

    def project(self, value, floor):
        value = np.where(np.isfinite(value), value, 0.5)
        return np.clip(value, 1e-12, 1 - 1e-12)

    def to_unconstrained(self, value):
        return np.log(value) - np.log1p(-value)

    def from_unconstrained(self, u):
        return 1.0 / (1.0 + np.exp(-u))

    def pullback(self, value, grad):
        return grad * value * (1 - value)


class _Simplex(Constraint):
    """Probability vectors along the last axis; softmax with the last logit pinned at 0."""

    name = "simplex"
    vector_only = True

    def free_size(self, size):
        return sp.sympify(size) - 1

    def feasible(self, value):
        ok = np.all(np.isfinite(value) & (value >= 0), axis=-1)
        return ok & (np.abs(value.sum(axis=-1) - 1) < 1e-8)

    def project(self, value, floor):
        value = np.where(np.isfinite(value), value, 0.0)
        value = np.maximum(value, 1e-12)
        return value / value.sum(axis=-1, keepdims=True)

    def to_unconstrained(self, value):
        logv = np.log(np.maximum(value, 1e-300))
        return (logv - logv[..., -1:])[..., :-1]

    def from_unconstrained(self, u):
        logits = np.concatenate([u, np.zeros(u.shape[:-1] + (1,))], axis=-1)
        logits = logits - logits.max(axis=-1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=-1, keepdims=True)

    def pullback(self, value, grad):
        full = value * (grad - np.sum(value * grad, axis=-1, keepdims=True))
        return full[..., :-1]


real = _Real()
positive = _Positive()
unit_interval = _UnitInterval()
simplex = _Simplex()
