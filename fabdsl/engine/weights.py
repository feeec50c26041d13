"""Reward-to-go and the weights of the policy terms (spec §2)."""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from ..errors import DataError


def reward_to_go(rewards: np.ndarray, mask: np.ndarray, discount: float) -> np.ndarray:
    """Q[i, t] = sum_{j >= t} discount**(j - t) * rewards[i, j] within each sequence."""
    r = np.where(mask, rewards, 0.0)
    # A first-order recursive filter run backwards in time; padding (zero reward) comes
    # first in reversed order, so it adds nothing.
    q = lfilter([1.0], [1.0, -discount], r[:, ::-1], axis=1)[:, ::-1]
    return q * mask


def transform(Q: np.ndarray, mask: np.ndarray, transform: str, normalise: str, tau: float,
              source: str = "data") -> np.ndarray:
    """Non-negative step weights from reward-to-go: ``shift``, ``exp`` or ``raw``, then
    ``mean`` normalisation (mean weight 1 over all steps) or ``none``."""
    valid = Q[mask]
    if transform == "shift":
        w = Q - valid.min()
        if not np.any(w[mask] > 0):  # constant reward-to-go carries no preference
            w = np.ones_like(Q)
    elif transform == "exp":
        w = np.exp((Q - valid.max()) / tau)
    elif transform == "raw":
        bad = (Q < 0) & mask
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise DataError(
                f"{source}: the reward-to-go is negative ({Q[i, t]:.4g}) at sequence {i}, step "
                f"{t}, but weights must be >= 0 under Weights(transform='raw'); use 'shift' "
                f"or 'exp'"
            )
        w = Q.copy()
    else:
        raise ValueError(f"unknown weight transform {transform!r}")
    w = np.where(mask, w, 0.0)
    if normalise == "mean":
        mean = w[mask].mean()
        w = w / mean if mean > 0 else np.where(mask, 1.0, 0.0)
    return w
