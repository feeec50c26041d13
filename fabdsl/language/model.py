"""The `Model` declaration: what a model file builds, top to bottom like the mathematics."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from ..errors import ModelError
from .dynamics import (
    FixedInitial,
    Learned,
    LogScore,
    NearestRank,
    Softmax,
    Stationary,
    Tabular,
    Uniform,
)
from .families import Family
from .spaces import Discrete, Real
from .structured import Structured

WEIGHT_TRANSFORMS = ("shift", "exp", "raw")
WEIGHT_NORMALISATIONS = ("mean", "none")


@dataclass(frozen=True)
class States:
    """Hidden states: at most `max` of them, each with a numeric value (default 1..max)."""

    max: int
    values: tuple[float, ...] | None = None

    def __post_init__(self):
        if not isinstance(self.max, (int, np.integer)) or self.max < 1:
            raise ModelError(f"States(max=...) needs an integer of at least 1, got {self.max!r}")
        if self.values is not None:
            values = tuple(float(v) for v in self.values)
            if len(values) != self.max:
                raise ModelError(
                    f"States(values=...) has {len(values)} values for max={self.max} states"
                )
            if len(set(values)) != len(values):
                raise ModelError(f"States(values=...) must be distinct, got {values}")
            object.__setattr__(self, "values", values)

    def value_array(self) -> np.ndarray:
        if self.values is None:
            return np.arange(1, self.max + 1, dtype=float)
        return np.array(self.values, dtype=float)


@dataclass(frozen=True)
class Weights:
    """How reward-to-go becomes the non-negative weight of each step's policy term (spec §2).

    transform: ``shift`` (Q - min Q), ``exp`` (exp((Q - max Q) / tau)) or ``raw`` (Q as is,
    an error where negative); normalise: ``mean`` (w / mean w) or ``none``.
    """

    transform: str = "shift"
    normalise: str = "mean"
    tau: float = 1.0

    def __post_init__(self):
        if self.transform not in WEIGHT_TRANSFORMS:
            raise ModelError(
                f"Weights(transform={self.transform!r}): expected one of {WEIGHT_TRANSFORMS}"
            )
        if self.normalise not in WEIGHT_NORMALISATIONS:
            raise ModelError(
                f"Weights(normalise={self.normalise!r}): expected one of {WEIGHT_NORMALISATIONS}"
            )
        if not self.tau > 0:
            raise ModelError(f"Weights(tau={self.tau!r}) must be positive")


@dataclass
class Variable:
    """A declared data column: its symbol(s), its space and the data-file key it is read from."""

    role: str  # "action", "observation", "features" or "input" (a further stream:
    # "observation")
    key: str
    space: Real | Discrete
    symbols: tuple[sp.Symbol, ...]
    family: Family | None = None  # for an input: the distribution `simulate` draws it from
    source: Variable | None = None  # for a lag: the observation stream it lags
    start: float = 0.0  # for a lag: the value before each sequence's first step

    @property
    def symbol(self):
        """The sympy symbol for a scalar column, a tuple of symbols for a vector."""
        return self.symbols[0] if self.space.dim is None else self.symbols


def _check_draw(model: str, name: str, draw) -> None:
    """An input's `draw` is a plain family whose parameters are all numbers."""
    where = f"model {model!r}: model.input({name!r}, ..., draw=...)"
    if not isinstance(draw, Family) or not draw.has_sampler():
        raise ModelError(f"{where} takes a family with a sampler, such as "
                         f"fd.Normal(loc=0, scale=1), got {draw!r}")
    for key, value in draw.bindings.items():
        entries = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
        try:
            [float(v) for v in entries]
        except (TypeError, ValueError):
            raise ModelError(f"{where}: parameter {key!r} of {draw.name} must be a number "
                             f"(the input does not depend on the state), got "
                             f"{value!r}") from None


@dataclass
class Model:
    """A partially observed decision process with reward, declared for FABPS.

    Parameters
    ----------
    name
        Shown in summaries and recorded in result files.
    states
        `States` (or an int, the maximum number of hidden states).
    discount
        beta in [0, 1): the discount of the reward-to-go weights.
    weights
        `Weights`: transform and normalisation of the reward-to-go.
    """

    name: str
    states: States | int
    discount: float = 0.9
    weights: Weights = field(default_factory=Weights)

    def __post_init__(self):
        if isinstance(self.states, (int, np.integer)):
            self.states = States(max=int(self.states))
        if not isinstance(self.states, States):
            raise ModelError(f"Model(states=...) takes fd.States(max=K), got {self.states!r}")
        if not (0 <= float(self.discount) < 1):
            raise ModelError(f"Model(discount={self.discount!r}): expected 0 <= discount < 1")
        self.state = sp.Symbol("s", real=True)
        self.variables: dict[str, Variable] = {}
        self.streams: list[Variable] = []  # observation streams after the first
        self.inputs: list[Variable] = []  # per-step covariate columns (model.input)
        self.lags: list[Variable] = []  # previous observations (model.lag)
        self.transition_family = None
        self.initial_distribution = Uniform()
        self.reward_spec = None  # sympy expression, "recorded" or None
        self._default_transition = Tabular()

    # ---- spaces -------------------------------------------------------------------------
    def action(self, space: Real | Discrete, name: str = "a"):
        """Declare the action space; returns its sympy symbol (a tuple for a vector)."""
        return self._declare("action", "actions", space, name)

    def observation(self, space: Real | Discrete, name: str = "o"):
        """Declare an observation stream; returns its sympy symbol (a tuple for a vector).

        The first call declares the observation (data key ``observations``). Each further
        call, with its own `name`, declares another stream, read from the data key (or
        table column) `name`; each stream gets its own family, and the streams are
        independent given the state.
        """
        if "observation" not in self.variables:
            return self._declare("observation", "observations", space, name)
        taken = [v.key for v in self.declared()] + \
            [str(sym) for v in self.declared() for sym in v.symbols]
        reserved = ("observations", "actions", "rewards", "lengths", "states", "features",
                    "seed", "reward", "state")
        if name in taken or name in reserved:
            raise ModelError(
                f"model {self.name!r}: a second observation stream needs a name of its own "
                f"(model.observation(space, name='rt')); {name!r} is "
                f"{'a data-file key' if name in reserved else 'already declared'}"
            )
        var = self._variable("observation", name, space, name)
        self.streams.append(var)
        return var.symbol

    def features(self, space: Real, name: str = "f"):
        """Declare extra per-step feature columns (data key ``features``, shape (n, T, dim)).

        They are covariates for feature policies such as `fd.LinearGaussian`; returns their
        sympy symbols (a tuple for ``Real(dim)``).
        """
        if not isinstance(space, Real):
            raise ModelError(f"model {self.name!r}: features must be fd.Real(dim), got {space!r}")
        return self._declare("features", "features", space, name)

    def input(self, name: str, space: Real | Discrete, draw: Family | None = None):
        """Declare a per-step covariate column, read from the data key (or table column)
        `name`; returns its sympy symbol (a tuple ``name0, name1, ...`` for ``Real(d)``).

        Inputs are given, never modelled: they may appear in any family's parameter
        expressions, with `fd.coef` coefficients (``p=fd.sigmoid(b0 + b1*u)``), and every
        step inside a sequence needs a finite value.

        Parameters
        ----------
        name
            The symbol's name and the data key.
        space
            ``fd.Real()``, ``fd.Real(d)`` or ``fd.Discrete(n)``.
        draw
            A family with numeric parameters, such as ``fd.Normal(loc=0, scale=1)``, that
            `fabdsl simulate` draws the input from, independently at every step (the data
            of a fit always give the inputs). Without it, simulating this model is an error.
        """
        if not isinstance(name, str) or not name.isidentifier():
            raise ModelError(f"model {self.name!r}: model.input needs a name that is a Python "
                             f"identifier, got {name!r}")
        taken = [v.key for v in self.declared()] + \
            [str(sym) for v in self.declared() for sym in v.symbols]
        reserved = ("observations", "actions", "rewards", "lengths", "states", "features",
                    "seed", "reward", "state", "x", "s", "c")
        if name in taken or name in reserved:
            raise ModelError(
                f"model {self.name!r}: model.input({name!r}, ...) needs a name of its own; "
                f"{name!r} is {'reserved' if name in reserved else 'already declared'}"
            )
        if draw is not None:
            _check_draw(self.name, name, draw)
        var = self._variable("input", name, space, name)
        var.family = draw
        self.inputs.append(var)
        return var.symbol

    def lag(self, symbol, start: float = 0.0):
        """The previous observation of a stream, o_{t-1}, as a symbol for family parameter
        expressions (an autoregressive observation: ``fd.Normal(loc=c + phi*lag, ...)``).

        Parameters
        ----------
        symbol
            A declared scalar observation symbol (the first stream or a further one).
        start
            The value taken for o_{-1} at each sequence's first step.

        The lag is computed from the data (a missing o_{t-1} makes the step missing for
        the families that use it) and generated step by step by `fabdsl simulate`.
        """
        stream = next((v for v in self.declared()
                       if v.role == "observation" and v.space.dim is None
                       and (symbol is v.symbol or symbol == v.symbol)), None)
        if stream is None:
            raise ModelError(
                f"model {self.name!r}: model.lag({symbol!r}) needs a declared scalar "
                f"observation symbol (model.observation(fd.Real()) returns one)")
        try:
            start = float(start)
        except (TypeError, ValueError):
            raise ModelError(f"model {self.name!r}: model.lag(..., start=...) must be a "
                             f"number, got {start!r}") from None
        if not np.isfinite(start):
            raise ModelError(f"model {self.name!r}: model.lag(..., start={start}) must be "
                             f"finite")
        existing = next((v for v in self.lags if v.source is stream), None)
        if existing is not None:
            if existing.start != start:
                raise ModelError(f"model {self.name!r}: the lag of {stream.symbol} is "
                                 f"declared twice with different starts")
            return existing.symbol
        name = f"{stream.symbol}_lag"
        var = self._variable("lag", f"{stream.key}@lag", stream.space, name)
        var.source, var.start = stream, start
        self.lags.append(var)
        return var.symbol

    def declared(self) -> list[Variable]:
        """Every declared data column: action, observation, features, further streams,
        inputs."""
        return list(self.variables.values()) + list(self.streams) + list(self.inputs)

    def _declare(self, role, key, space, name):
        if role in self.variables:
            raise ModelError(f"model {self.name!r} declares its {role} space twice")
        var = self._variable(role, key, space, name)
        self.variables[role] = var
        return var.symbol

    def _variable(self, role, key, space, name) -> Variable:
        if not isinstance(space, (Real, Discrete)):
            raise ModelError(
                f"model {self.name!r}: the {role} space must be fd.Real() or fd.Discrete(n), "
                f"got {space!r}"
            )
        if space.dim is None:
            symbols = (sp.Symbol(name, real=True),)
        else:
            symbols = tuple(sp.Symbol(f"{name}{j}", real=True) for j in range(space.dim))
        return Variable(role, key, space, symbols)

    # ---- families -----------------------------------------------------------------------
    def observe(self, symbol, family: Family) -> None:
        """Declare the family p_o(o | s) of the observation stream `symbol`."""
        stream = next((v for v in self.streams if symbol is v.symbol or symbol == v.symbol),
                      None)
        if stream is None:
            self._attach("observation", symbol, family)
            return
        self._check_family("observation", family)
        if stream.family is not None:
            raise ModelError(f"model {self.name!r} gives the observation stream "
                             f"{stream.key!r} a family twice")
        stream.family = family

    def act(self, symbol, family: Family) -> None:
        """Declare the policy family pi(a | s)."""
        self._attach("action", symbol, family)

    def _attach(self, role, symbol, family):
        var = self.variables.get(role)
        if var is None:
            raise ModelError(
                f"model {self.name!r}: declare the {role} space with model.{role}(...) before "
                f"giving it a family"
            )
        if symbol is not var.symbol and symbol != var.symbol:
            raise ModelError(
                f"model {self.name!r}: {symbol!r} is not the declared {role} symbol {var.symbol!r}"
            )
        self._check_family(role, family)
        if var.family is not None:
            raise ModelError(f"model {self.name!r} gives the {role} a family twice")
        var.family = family

    def _check_family(self, role, family):
        if not isinstance(family, (Family, Structured)):
            raise ModelError(
                f"model {self.name!r}: the {role} family must be an fd family such as "
                f"fd.Normal(...), fd.Mixture(...) or fd.LinearGaussian(...), got {family!r}"
            )

    def transition(self, family: Tabular | NearestRank | Softmax) -> None:
        """Declare the transition family p(s_t | s_{t-1}, a_{t-1}[, inputs_t])."""
        if not isinstance(family, (Tabular, NearestRank, Softmax, LogScore)):
            raise ModelError(
                f"model {self.name!r}: the transition must be fd.Tabular(...), "
                f"fd.NearestRank(...), fd.Softmax(...) or fd.LogScore(...), got {family!r}"
            )
        self.transition_family = family

    def initial(self, distribution: Uniform | FixedInitial | Learned | Stationary) -> None:
        """Declare the initial distribution p0 (default uniform)."""
        if not isinstance(distribution, (Uniform, FixedInitial, Learned, Stationary)):
            raise ModelError(
                f"model {self.name!r}: the initial distribution must be fd.Uniform(), "
                f"fd.FixedInitial(probs), fd.Learned() or fd.Stationary(), got "
                f"{distribution!r}"
            )
        self.initial_distribution = distribution

    def reward(self, expr) -> None:
        """Declare r(s, a[, o]) as an expression, or ``"recorded"`` to read the data's rewards."""
        if isinstance(expr, str):
            if expr != "recorded":
                raise ModelError(
                    f"model {self.name!r}: reward must be an expression or 'recorded', got {expr!r}"
                )
            self.reward_spec = "recorded"
            return
        self.reward_spec = sp.sympify(expr)

    # ---- conveniences -------------------------------------------------------------------
    @property
    def transition_spec(self):
        return self.transition_family or self._default_transition

    def __repr__(self) -> str:
        return f"Model({self.name!r}, states={self.states.max})"
