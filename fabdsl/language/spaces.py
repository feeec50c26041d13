"""Action and observation spaces: what values a data column may take."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Real:
    """Real values: a scalar (``dim=None``) or a vector of ``dim`` entries.

    Families declared ``elementwise`` apply independently to each entry of a vector, with
    their own parameters per entry (a diagonal Gaussian, say).
    """

    dim: int | None = None

    discrete = False

    @property
    def width(self) -> int:
        """Entries per step."""
        return 1 if self.dim is None else self.dim

    def describe(self) -> str:
        return "real" if self.dim is None else f"real^{self.dim}"


@dataclass(frozen=True)
class Discrete:
    """Finite set of categories 0, 1, ..., n-1, stored as integers.

    `labels` (optional) names the categories in order: a table column holding these
    strings reads label j as category j (without them, a table's distinct strings are
    sorted).
    """

    n: int
    labels: tuple[str, ...] | None = None

    discrete = True
    dim = None
    width = 1

    def __post_init__(self):
        if not isinstance(self.n, (int, np.integer)) or self.n < 2:
            raise ValueError(f"Discrete(n) needs an integer n >= 2 categories, got {self.n!r}")
        if self.labels is not None:
            labels = tuple(str(v) for v in self.labels)
            if len(labels) != self.n or len(set(labels)) != self.n:
                raise ValueError(f"Discrete({self.n}, labels=...) needs {self.n} distinct "
                                 f"labels, got {self.labels!r}")
            object.__setattr__(self, "labels", labels)

    def describe(self) -> str:
        return f"discrete({self.n})"

