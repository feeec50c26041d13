"""The wFIC penalties and their FAB tangent factors (spec §3-4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..reductions import weighted_column_sums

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
        """(K,) sum of coef q; zeros for a term without parameters, which neither
        penalises nor tilts (a pass over q saved for a known family)."""
        if not np.any(self.D > 0):
            return np.zeros(q.shape[-1])
        return weighted_column_sums(self.coef, q)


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
