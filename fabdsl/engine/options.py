"""The options of a fit: every choice the FABPS iteration and its search take."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fb_compiled

CRITERIA = ("wfic", "fic", "ml")
INITS = ("auto", "kmeans", "random", "spread")
KERNELS = ("auto", "compiled", "numpy", "fused")


@dataclass
class FitOptions:
    """Options of a fit; every random choice flows from `seed`."""

    criterion: str = "wfic"
    max_states: int | None = None
    restarts: int = 3
    seed: int = 0
    max_iter: int = 300
    tol: float = 1e-7
    # states with N_k < threshold * (number of steps) are removed, and states below the
    # support floor (criterion.support_floor); 0 turns all shrinkage off
    shrink_threshold: float = 1e-3
    moves: bool = True  # delete moves after each converged path
    # Merge moves as well: measured on paper_synthetic, helicopter and gaussian_hmm data
    # (benchmarks/search_moves.py) they never changed the outcome and cost 15-50 % more time.
    merge: bool = False
    screen_iter: int = 8  # iterations a move candidate gets before candidates are ranked
    finalists: int = 2  # candidates run to convergence per search round
    # data of fewer steps run every move candidate to convergence, unscreened: there an
    # iteration costs little and 8 iterations misrank candidates that are still shrinking
    # (docs/small-data.md); 0 always screens
    screen_min_steps: int = 1000
    search_tol: float = 1e-5  # convergence of finalists; the kept state is then run to `tol`
    init: str = "auto"  # "auto", "kmeans", "random" or "spread"; see `init_method`
    jobs: int = 1  # processes for restarts and move candidates; results equal the serial ones
    # forward-backward: "compiled" (numba, the `fast` extra), "numpy", "fused" (the
    # log-densities and M-step statistics inside the compiled pass, for a model whose
    # emissions are all closed-form: `engine.backend`), or "auto" (compiled when numba is installed,
    # fused on long data where possible); all agree to rounding (tests/test_kernels.py)
    kernel: str = "auto"

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion {self.criterion!r}: expected one of {CRITERIA}")
        if self.init not in INITS:
            raise ValueError(f"init {self.init!r}: expected one of {', '.join(INITS)}")
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel {self.kernel!r}: expected one of {', '.join(KERNELS)}")
        if self.kernel in ("compiled", "fused") and not fb_compiled.available():
            raise ValueError(f"kernel {self.kernel!r} needs numba: pip install 'fabdsl[fast]'")
        for name in ("restarts", "max_iter", "screen_iter", "finalists", "jobs"):
            if not (isinstance(getattr(self, name), (int, np.integer))
                    and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer of at least 1, "
                                 f"got {getattr(self, name)!r}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise ValueError(f"seed must be an integer of at least 0, got {self.seed!r}")
        if not (isinstance(self.screen_min_steps, (int, np.integer))
                and self.screen_min_steps >= 0):
            raise ValueError(f"screen_min_steps must be an integer of at least 0, "
                             f"got {self.screen_min_steps!r}")
        for name in ("tol", "search_tol"):  # 0: always run max_iter iterations
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.shrink_threshold < 1:
            raise ValueError(f"shrink_threshold must be in [0, 1), got {self.shrink_threshold!r}")
        if self.max_states is not None and not (
                isinstance(self.max_states, (int, np.integer)) and self.max_states >= 1):
            raise ValueError(f"max_states must be an integer of at least 1, "
                             f"got {self.max_states!r}")
