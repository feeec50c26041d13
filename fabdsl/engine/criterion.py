"""The wFIC penalties and their FAB tangent factors (spec §3-4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TINY = 1e-300


@dataclass
class PenaltyTerm:
    """(D_k / 2) log(sum_{i,t} coef[i, t] q[i, t, k]) for each state k.

    `coef` says which steps the parameters explain and how they count: 1 for an
    observation family (N_k), w for a policy (W_k), [t < T_i - 1] for from-state rows.
    """

    label: str
    D: np.ndarray  # (K,)
    coef: np.ndarray  # (n, T)

    def occupancy(self, q: np.ndarray) -> np.ndarray:
        return np.einsum("nt,ntk->k", self.coef, q)


def penalty(terms: list[PenaltyTerm], q: np.ndarray) -> float:
    """sum over terms and states of (D_k / 2) log occupancy_k."""
    total = 0.0
    for term in terms:
        if np.any(term.D > 0):
            occ = np.maximum(term.occupancy(q), TINY)
            total += float(np.sum(0.5 * term.D * np.log(occ)))
    return total


def fab_log_factor(terms: list[PenaltyTerm], q_prev: np.ndarray) -> np.ndarray:
    """log delta[i, t, k] = - sum_terms D_k coef[i, t] / (2 occupancy_k(q_prev)).

    The tangent of each concave log penalty at q_prev; linear in q, so it acts as a
    per-step emission factor in the E-step.
    """
    out = np.zeros_like(q_prev)
    for term in terms:
        if np.any(term.D > 0):
            occ = np.maximum(term.occupancy(q_prev), TINY)
            out -= term.coef[..., None] * (0.5 * term.D / occ)[None, None, :]
    return out
