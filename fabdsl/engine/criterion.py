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
    return penalty_from(terms, [term.occupancy(q) for term in terms])


def penalty_from(terms: list[PenaltyTerm], occupancies: list[np.ndarray]) -> float:
    """The penalty from each term's occupancies (summed over the parts of sharded data)."""
    total = 0.0
    for term, occ in zip(terms, occupancies, strict=True):
        if np.any(term.D > 0):
            total += float(np.sum(0.5 * term.D * np.log(np.maximum(occ, TINY))))
    return total


def fab_scales(terms: list[PenaltyTerm], occupancies: list[np.ndarray]) -> list[np.ndarray]:
    """D_k / (2 occupancy_k) of each term: the slope of its log penalty at q_prev."""
    return [0.5 * term.D / np.maximum(occ, TINY) for term, occ in zip(terms, occupancies,
                                                                      strict=True)]


def fab_log_factor(terms: list[PenaltyTerm], q_prev: np.ndarray,
                   scales: list[np.ndarray] | None = None) -> np.ndarray:
    """log delta[i, t, k] = - sum_terms D_k coef[i, t] / (2 occupancy_k(q_prev)).

    The tangent of each concave log penalty at q_prev; linear in q, so it acts as a
    per-step emission factor in the E-step. `scales` (from `fab_scales`) replaces the
    occupancies of q_prev where those are sums over sharded data.
    """
    if scales is None:
        scales = fab_scales(terms, [term.occupancy(q_prev) for term in terms])
    out = None
    for term, scale in zip(terms, scales, strict=True):
        if np.any(term.D > 0):
            part = term.coef[..., None] * scale[None, None, :]
            out = -part if out is None else out - part
    if out is None:  # no term has parameters (terms is never empty here)
        return np.zeros(terms[0].coef.shape + (len(terms[0].D),))
    return out
