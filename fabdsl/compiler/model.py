"""Compile a `Model` declaration, and bind the compiled model to a data set.

`compile_model` checks the declaration and derives everything that does not depend on the
data; `CompiledModel.bind` returns the `BoundModel` the engine iterates on: emission
components, a transition family, an initial distribution and step rewards, each exposing
only the engine's generic hooks.
"""

from __future__ import annotations

import hashlib

import numpy as np
import sympy as sp

from ..errors import DataError, ModelError
from ..io.data import Dataset
from ..language.dynamics import LogScore, NearestRank, Softmax, Stationary, Tabular
from ..language.model import Model
from ..language.structured import LinearGaussian, Mixture, Multinomial, MultivariateNormal
from .dynamics import (
    InitialDistribution,
    NearestRankTransition,
    StationaryCoupling,
    TabularTransition,
)
from .family import K_SYMBOL, CompiledFamily
from .linear import CompiledLinearGaussian
from .mixture import CompiledMixture
from .multinomial import CompiledMultinomial
from .mvn import CompiledMultivariateNormal
from .score import LogScoreTransition
from .softmax import SoftmaxTransition
from .symbolic import NoClosedFormError, broadcast, lambdify, split_statistics


class CompiledModel:
    """A checked declaration with its compiled families."""

    def __init__(self, model: Model, where: str = "model", source: str | None = None):
        self.declaration = model
        self.where = where
        self.name = model.name
        self.values = model.states.value_array()
        self.n_max = model.states.max
        self.discount = float(model.discount)
        self.weights = model.weights
        self._source = source
        obs = model.variables.get("observation")
        act = model.variables.get("action")
        if obs is None:
            raise ModelError(f"{where}: model {model.name!r} declares no observation space")
        if obs.family is None:
            raise ModelError(
                f"{where}: model {model.name!r} declares no observation family "
                f"(model.observe(o, fd.Normal(...)))"
            )
        if act is not None and act.family is None:
            raise ModelError(
                f"{where}: model {model.name!r} declares an action space but no policy "
                f"(model.act(a, fd.Normal(...)))"
            )
        self.observation = compile_piece(obs.family, obs, model, f"{where}: observation")
        self.policy = (compile_piece(act.family, act, model, f"{where}: policy")
                       if act is not None else None)
        self.streams = [self._compile_stream(var) for var in getattr(model, "streams", [])]
        for fam in self.families:
            fam.check_fixed(self.values)
        self._check_transition(act)
        (self.reward_kind, self.reward_fn, self.reward_uses_state,
         self.reward_uses_observation, self.reward_split) = self._compile_reward(obs, act)

    @property
    def source(self) -> str | None:
        """The model file's text (None for a model built in Python)."""
        return self._source

    @property
    def source_hash(self) -> str:
        """SHA-256 of the model file, or of the compiled description for a model built in
        Python (so two different declarations never share a hash)."""
        text = self._source if self._source is not None else self.describe()
        return hashlib.sha256(text.encode()).hexdigest()

    def _compile_stream(self, var):
        """A further observation stream: a plain family of its own (one per stream)."""
        where = f"{self.where}: observation stream {var.key!r}"
        if var.family is None:
            raise ModelError(f"{where} has no family (model.observe({var.key}, fd.Normal(...)))")
        if isinstance(var.family, (Mixture, LinearGaussian)):
            raise ModelError(f"{where}: a further stream takes a plain family such as "
                             f"fd.Normal(...) or fd.Categorical(); {var.family.name} is "
                             f"available on the first observation or the policy")
        return compile_piece(var.family, var, self.declaration, where)

    @property
    def families(self) -> list[CompiledFamily]:
        """The emissions' families in the engine's order: observation, policy, streams."""
        return [f for f in (self.observation, self.policy) if f is not None] + self.streams

    @staticmethod
    def family_key(fam) -> str:
        """The key of a family's entry in a state object of a result or truth file:
        "observation", "policy", or a further stream's name."""
        if fam.role == "action":
            return "policy"
        key = fam.variable.key
        return "observation" if key == "observations" else key

    def _check_transition(self, act):
        spec = self.declaration.transition_spec
        if isinstance(spec, Tabular) and spec.by_action and (act is None or not act.space.discrete):
            raise ModelError(
                f"{self.where}: Tabular(by_action=True) needs a discrete action space"
            )
        if isinstance(spec, NearestRank) and act is None:
            raise ModelError(f"{self.where}: NearestRank needs an action space")
        if isinstance(self.declaration.initial_distribution, Stationary) and not (
                isinstance(spec, Tabular) and not spec.by_action):
            raise ModelError(
                f"{self.where}: the initial distribution fd.Stationary() is the stationary "
                f"vector of one transition matrix; it needs fd.Tabular() (without "
                f"by_action), but the transition is {spec.describe()}")
        if isinstance(spec, Softmax):
            SoftmaxTransition(spec, self.declaration, None, self.where)  # checks the features
        if isinstance(spec, LogScore):
            LogScoreTransition(spec, self.declaration, None, self.where)  # checks the score

    def _compile_reward(self, obs, act):
        spec = self.declaration.reward_spec
        if spec is None:
            return "none", None, False, False, None
        if spec == "recorded":
            return "recorded", None, False, False, None
        s = self.declaration.state
        symbols = [s, *(act.symbols if act else ()), *obs.symbols]
        extra = spec.free_symbols - set(symbols)
        if extra:
            raise ModelError(
                f"{self.where}: the reward {spec} uses unknown symbols {sorted(map(str, extra))}; "
                f"it may use the state value, the action and the observation"
            )
        uses_obs = bool(spec.free_symbols & set(obs.symbols))
        return ("expression", lambdify(symbols, spec), s in spec.free_symbols, uses_obs,
                _split_reward(spec, s, symbols[1:]))

    def counts(self) -> dict:
        """Free-parameter counts as sympy expressions of K (per state and global)."""
        per_state_trans, global_trans = self.transition_piece().count_expr(K_SYMBOL)
        init = self.initial_piece()
        out = {"observation": self.observation.count, "transition": per_state_trans,
               "global transition": global_trans, "global initial": init.count_expr(K_SYMBOL)}
        if self.policy is not None:
            out["policy"] = self.policy.count
        for fam in self.streams:
            out[f"observation {fam.variable.key}"] = fam.count
        for fam in self.families:  # parameters tied across states (fd.shared)
            if getattr(fam, "shared_count", 0):
                label = "policy" if fam.role == "action" else fam.role
                if fam in self.streams:
                    label = f"observation {fam.variable.key}"
                out[f"global {label}"] = fam.shared_count
        return out

    def initial_piece(self, n_sequences: int = 1) -> InitialDistribution:
        """The initial distribution, for `n_sequences` first steps."""
        init = InitialDistribution(self.declaration.initial_distribution, self.n_max,
                                   n_sequences, self.where)
        if init.stationary:
            init.couple = StationaryCoupling(self.transition_piece())
        return init

    def transition_piece(self, data: Dataset | None = None):
        """The transition family, bound to the previous actions of `data` (if given).

        Without data it still converts parameters and gives next-state probabilities
        from explicit actions (`step_probs`), as simulation needs.
        """
        spec = self.declaration.transition_spec
        act = self.declaration.variables.get("action")
        if isinstance(spec, Softmax):
            return SoftmaxTransition(spec, self.declaration, data, self.where)
        if isinstance(spec, LogScore):
            return LogScoreTransition(spec, self.declaration, data, self.where)
        if isinstance(spec, NearestRank):
            if data is None:
                shape = (1, 1, act.space.width)
                prev, lengths = np.zeros(shape), np.ones(1, dtype=int)
            else:
                prev, lengths = _previous(data.actions), data.lengths
            return NearestRankTransition(spec, self.declaration.state, act.symbols, prev,
                                         lengths, self.where)
        prev, n_actions = None, None
        if spec.by_action:
            n_actions = act.space.n
            if data is not None:
                prev = _previous(data.actions)[..., 0].astype(np.int64)
        deps = 0.0 if data is None else float(np.sum(data.lengths - 1))
        return TabularTransition(spec, prev, n_actions, deps)

    def bind(self, data: Dataset) -> BoundModel:
        return BoundModel(self, data)

    def emission_columns(self, data: Dataset) -> list[tuple]:
        """(family, data column (n, T, width), weighted) of each emission, in the engine's
        order: the observation, the policy (reward-weighted), the further streams."""
        out = [(self.observation, data.observations, False)]
        if self.policy is not None:
            out.append((self.policy, data.actions, True))
        out += [(fam, _stream_of(data, fam.variable.key), False) for fam in self.streams]
        return out

    def describe(self) -> str:
        """What `fabdsl check` prints."""
        d = self.declaration
        lines = [f"model {self.name!r}: at most {self.n_max} states, values "
                 f"{', '.join(f'{v:g}' for v in self.values)}; discount {self.discount:g}; "
                 f"weights {self.weights.transform}/{self.weights.normalise} "
                 f"(tau {self.weights.tau:g})"]
        for var in getattr(d, "inputs", []):
            drawn = (f"simulate draws it from {var.family!r}" if var.family is not None
                     else "simulate needs draw=")
            lines.append(f"input {var.key!r}: {var.space.describe()} (data key or column "
                         f"{var.key!r}; {drawn})")
        for var in getattr(d, "lags", []):
            lines.append(f"lag {var.symbol}: the previous {var.source.symbol}, "
                         f"{var.start:g} before each sequence's first step")
        for fam in self.families:
            label = "policy" if fam.role == "action" else fam.role
            if fam in self.streams:
                label = f"observation stream {fam.variable.key!r}"
            lines.append(f"{label}: {fam.family!r} on {fam.variable.space.describe()}")
            lines.extend(fam.describe_lines())
        counts = self.counts()
        lines.append(f"transition: {d.transition_spec.describe()}: per from-state "
                     f"{counts['transition']}, global {counts['global transition']}")
        lines.append(f"initial: {d.initial_distribution.describe()}: global "
                     f"{counts['global initial']}")
        reward = d.reward_spec
        if reward is None:
            reward = ("none declared: the data's 'rewards' if it has them, otherwise all "
                      "weights 1")
        lines.append(f"reward: {reward}")
        return "\n".join(lines)


SMALL_CACHE = 2**22  # entries of a per-state-set table worth keeping between iterations


def _previous(actions: np.ndarray) -> np.ndarray:
    """Action at t-1 stored at column t (column 0 is never used)."""
    prev = np.zeros_like(actions)
    prev[:, 1:] = actions[:, :-1]
    return prev


class BoundModel:
    """A compiled model on one data set: the pieces the engine iterates on."""

    def __init__(self, compiled: CompiledModel, data: Dataset):
        self.compiled = compiled
        self.data = data
        self.values = compiled.values
        self.lengths = data.lengths
        self.mask = data.mask
        self.emissions = [fam.bind(x, self.mask, weighted, data)
                          for fam, x, weighted in compiled.emission_columns(data)]
        self.transition = compiled.transition_piece(data)
        self.initial = compiled.initial_piece(data.n_sequences)
        self.discount = compiled.discount
        self.weight_options = compiled.weights
        self.reward_source = self._reward_source()
        self._fixed_rewards = None
        self._reward_columns = None  # `_reward_data`
        self._reward_terms = None  # the data terms of a separable reward (r_0, h_1, ...)
        self._table_for, self._table = None, None

    @property
    def has_policy(self) -> bool:
        return self.compiled.policy is not None

    @property
    def reward_kind(self) -> str:
        """The declared reward: "expression", "recorded" or "none"."""
        return self.compiled.reward_kind

    def _reward_source(self) -> str:
        """Recorded rewards when the data has them (spec §2), else the declared expression."""
        return "recorded" if self.data.rewards is not None else self.compiled.reward_kind

    def _check_reward_inputs(self) -> None:
        """A reward of the observation needs every observation; only weights need rewards,
        so a likelihood on data with gaps is still fine."""
        if self.reward_source != "expression" or not self.compiled.reward_uses_observation:
            return
        missing = np.isnan(self.data.observations).any(axis=-1) & self.mask
        if missing.any():
            i, t = np.argwhere(missing)[0]
            raise DataError(
                f"{self.data.source}: the reward uses the observation, which is missing "
                f"(NaN) at sequence {i}, step {t}; record rewards under key 'rewards' or "
                f"declare a reward without the observation"
            )

    @property
    def reward_depends_on_state(self) -> bool:
        return self.reward_source == "expression" and self.compiled.reward_uses_state

    @property
    def has_reward(self) -> bool:
        return self.reward_source != "none"

    def _reward_args(self, values):
        n, T = self.mask.shape
        return [values[None, None, :], *self._reward_data()], (n, T, len(values))

    def _reward_data(self) -> list[np.ndarray]:
        """The reward's action and observation columns, (n, T, 1) each, made once."""
        if self._reward_columns is None:
            data = self.data
            cols = []
            if data.actions is not None:
                cols += [data.actions[:, :, j, None] for j in range(data.actions.shape[2])]
            obs = np.nan_to_num(data.observations)  # padding only: missing values refused
            cols += [obs[:, :, j, None] for j in range(obs.shape[2])]
            self._reward_columns = cols
        return self._reward_columns

    def _rewards_without_state(self):
        self._check_reward_inputs()
        if self.reward_source == "recorded":
            return self.data.rewards
        if self.reward_source == "expression" and not self.compiled.reward_uses_state:
            args, shape = self._reward_args(self.values[:1])
            return broadcast(self.compiled.reward_fn(*args), shape)[..., 0] * self.mask
        return None

    def step_rewards(self, values: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """(n, T) reward per step: recorded, or the expected reward under the posterior q."""
        if not self.has_reward:
            return None
        if self._fixed_rewards is None:
            self._fixed_rewards = self._rewards_without_state()
        if self._fixed_rewards is not None:
            return self._fixed_rewards
        if self.compiled.reward_split is not None:
            return self._split_rewards(values, q)
        return np.einsum("ntk,ntk->nt", q, self._reward_table(values)) * self.mask

    def _split_rewards(self, values: np.ndarray, q: np.ndarray) -> np.ndarray:
        """E_q[r] of a reward r = r_0(x) + sum_m g_m(s) h_m(x): the state terms averaged
        under q (one (N, K) x (K, M) product) times the data terms, plus r_0 (q sums to 1
        on each step). No (n, T, K) table: at 10^6 steps and K = 8 it took 64 MB and most
        of the weight refresh."""
        g_fn, data_terms = self.compiled.reward_split
        n, T, K = q.shape
        G = np.stack([broadcast(g(values), (K,)) for g in g_fn], axis=1)  # (K, M)
        if self._reward_terms is None:
            data = [c[..., 0] for c in self._reward_data()]
            self._reward_terms = [broadcast(h(*data), (n, T)) for h in data_terms]
        rest, *h = self._reward_terms
        qg = (q.reshape(-1, K) @ G).reshape(n, T, -1)
        out = rest.copy()
        for m, hm in enumerate(h):
            out += hm * qg[..., m]
        return out * self.mask

    def _reward_table(self, values: np.ndarray) -> np.ndarray:
        """(n, T, K) reward of each step under each state value, kept for the last state
        set while it is small: an iteration on small data is mostly such overheads, and a
        move candidate keeps its states for several iterations."""
        key = tuple(values.tolist())
        if self._table_for == key:
            return self._table
        args, shape = self._reward_args(values)
        table = broadcast(self.compiled.reward_fn(*args), shape)
        if table.size <= SMALL_CACHE:
            self._table_for, self._table = key, table
        return table


def _split_reward(spec, s, others):
    """A reward written r_0(x) + sum_m g_m(s) h_m(x), x the action and observation
    symbols: ([g_m as numpy functions of s], [r_0, h_1, ... as functions of x]), or None
    where no such split exists (a term such as exp(s a)) or the reward ignores s."""
    if s not in spec.free_symbols:
        return None
    try:
        data_parts, state_parts = split_statistics(spec, [s])
    except NoClosedFormError:
        return None
    rest = sp.expand(spec - sum((g * h for g, h in zip(state_parts, data_parts,
                                                        strict=True)), sp.Integer(0)))
    if s in rest.free_symbols:
        return None
    return ([lambdify([s], g) for g in state_parts],
            [lambdify(others, e) for e in (rest, *data_parts)])


def _stream_of(data: Dataset, key: str) -> np.ndarray:
    if key not in data.streams:
        raise DataError(f"{data.source}: the model declares the observation stream {key!r}, "
                        f"which these data do not hold")
    return data.streams[key]


def compile_piece(family, variable, model: Model, where: str):
    """The compiled form of a declared family: plain, mixture or linear-Gaussian."""
    if isinstance(family, Mixture):
        return CompiledMixture(family, variable, model.state, where)
    if isinstance(family, LinearGaussian):
        return CompiledLinearGaussian(family, variable, model, where)
    if isinstance(family, MultivariateNormal):
        return CompiledMultivariateNormal(family, variable, where)
    if isinstance(family, Multinomial):
        return CompiledMultinomial(family, variable, where)
    return CompiledFamily(family, variable, model.state, where,
                          inputs=[*getattr(model, "inputs", ()), *getattr(model, "lags", ())])


def compile_model(model: Model, where: str = "model", source: str | None = None) -> CompiledModel:
    """Compile a declaration; errors are `ModelError` naming `where`."""
    if not isinstance(model, Model):
        raise ModelError(f"{where}: expected an fd.Model, got {type(model).__name__}")
    return CompiledModel(model, where, source)

