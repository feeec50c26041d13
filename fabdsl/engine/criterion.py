"""The wFIC penalties, their FAB tangent factors (spec §3-4) and the support floor.

The support floor (docs/algorithm.md, "What the Laplace step needs"): a block of D_k
parameters explained by an occupancy N_k is only approximated by (D_k / 2) log N_k when
N_k >= D_k. Below that its Hessian, a sum of N_k rank-one score terms, is singular, and
the maximised likelihood is unbounded (a scale collapses onto the block's few steps).
The engine removes such states before the criterion is evaluated (`unsupported`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..reductions import weighted_column_sums

# A penalised block needs an occupancy of at least SUPPORT x its free parameters: N >= D is
# necessary (the rank of the Hessian), twice that measured (docs/algorithm.md).
SUPPORT = 2.0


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


def log_count(occ: np.ndarray) -> np.ndarray:
    """log N where N >= 1, 0 below: the penalty of a block that explains less than one
    step. Its parameters are then barely constrained by data, so their marginal is the
    prior's integral, 1 (exactly so at N = 0); and no penalty may be negative, since a
    marginal likelihood never exceeds the maximised likelihood. The support floor keeps
    every surviving state above this region; only a lone survivor can fall in it."""
    occ = np.asarray(occ, dtype=float)
    return np.log(occ, out=np.zeros_like(occ), where=occ >= 1.0)


def penalty(terms: list[PenaltyTerm], q: np.ndarray) -> float:
    """sum over terms and states of (D_k / 2) log occupancy_k."""
    return penalty_from(terms, [term.occupancy(q) for term in terms])


def penalty_from(terms: list[PenaltyTerm], occupancies: list[np.ndarray]) -> float:
    """The penalty from each term's occupancies (summed over the parts of sharded data)."""
    total = 0.0
    for term, occ in zip(terms, occupancies, strict=True):
        if np.any(term.D > 0):
            total += float(np.sum(0.5 * term.D * log_count(occ)))
    return total


def fab_scales(terms: list[PenaltyTerm], occupancies: list[np.ndarray]) -> list[np.ndarray]:
    """D_k / (2 occupancy_k) of each term: the slope of its log penalty at q_prev."""
    return [fab_slope(term.D, occ) for term, occ in zip(terms, occupancies, strict=True)]


def fab_slope(D, occ) -> np.ndarray:
    """D / (2 N), the slope of the penalty (D / 2) `log_count`(N); 0 where N is below 1,
    where `log_count` is flat."""
    occ = np.asarray(occ, dtype=float)
    return np.divide(0.5 * D, occ, out=np.zeros_like(occ), where=occ >= 1.0)


def support_floor(D: np.ndarray) -> np.ndarray:
    """The smallest occupancy at which a block of D free parameters is supported."""
    return SUPPORT * np.asarray(D, dtype=float)


def unsupported(dims: list[np.ndarray], occupancies: list[np.ndarray]) -> np.ndarray:
    """(K,) True for a state with a penalised block whose occupancy is below its floor."""
    K = len(occupancies[0]) if occupancies else 0
    out = np.zeros(K, dtype=bool)
    for D, occ in zip(dims, occupancies, strict=True):
        D = np.broadcast_to(np.asarray(D, dtype=float), (K,))
        out |= (D > 0) & (np.asarray(occ) < support_floor(D))
    return out


def shortfall(dims: list[tuple[str, np.ndarray]], occupancies: list[np.ndarray],
              k: int) -> list[str]:
    """Readable 'label: occupancy x for d free parameters' for state k's blocks below
    their floors."""
    out = []
    for (label, D), occ in zip(dims, occupancies, strict=True):
        d, n = float(np.broadcast_to(D, np.shape(occ))[k]), float(occ[k])
        if d > 0 and n < float(support_floor(d)):
            out.append(f"{label}: occupancy {n:.3g} for {d:g} free parameter(s), "
                       f"floor {float(support_floor(d)):g}")
    return out
