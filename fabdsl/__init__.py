"""fabdsl: a modeling language for Factorized Asymptotic Bayesian Policy Search on POMDPs.

Declare a model (states, spaces, families, reward, discount) with the names exported here,
then fit it with `fit` or the ``fabdsl`` command line.

The public names are imported on first use, not by ``import fabdsl``: numpy, sympy and
numba take a second or more to import, and the command line (``python -m fabdsl``, the
``fabdsl`` script) must have its interrupt handler in place before that second, so that a
Ctrl-C during the imports ends the run like one during the fit (exit 130, one line,
nothing written; `fabdsl.interrupt`). When this package is imported as the command line's,
the handler is installed here, before anything else is imported.
"""

from __future__ import annotations

import importlib
import os
import sys
import types


def _started_as_command() -> bool:
    """True when this import is the start of ``python -m fabdsl[.x]`` or of the ``fabdsl``
    console script, never for a program or a notebook that imports fabdsl."""
    argv0 = sys.argv[0] if sys.argv else ""
    if argv0 == "-m":  # python -m MODULE, while MODULE is being located (documented)
        orig = list(getattr(sys, "orig_argv", []))
        for i, token in enumerate(orig[1:], 1):
            if token.startswith("-m"):
                name = token[2:] or (orig[i + 1] if i + 1 < len(orig) else "")
                return name == "fabdsl" or name.startswith("fabdsl.")
        return False
    script = getattr(sys.modules.get("__main__"), "__file__", None) or ""
    names = ("fabdsl", "fabdsl.exe", "fabdsl-script.py")
    return os.path.basename(argv0) in names and os.path.basename(script) in names


if _started_as_command():
    from . import interrupt as _interrupt

    _interrupt.install()

__version__ = "0.1.0"

# public name -> the module that defines it (relative to this package)
_EXPORTS = {
    "DataError": ".errors", "FabdslError": ".errors", "ModelError": ".errors",
    "positive": ".language.constraints", "real": ".language.constraints",
    "simplex": ".language.constraints", "unit_interval": ".language.constraints",
    "FixedInitial": ".language.dynamics", "Learned": ".language.dynamics",
    "NearestRank": ".language.dynamics", "Tabular": ".language.dynamics",
    "Uniform": ".language.dynamics", "Softmax": ".language.dynamics",
    "Stationary": ".language.dynamics", "LogScore": ".language.dynamics",
    "s_prev": ".language.dynamics", "s_next": ".language.dynamics",
    "Categorical": ".language.families", "Family": ".language.families",
    "Free": ".language.families", "Laplace": ".language.families",
    "Normal": ".language.families", "free": ".language.families",
    "Poisson": ".language.families", "Bernoulli": ".language.families",
    "Gamma": ".language.families", "LogNormal": ".language.families",
    "CategoricalLogits": ".language.families", "Coefficient": ".language.families",
    "coef": ".language.families", "sigmoid": ".language.families",
    "exp": ".language.families",
    "shared": ".language.families", "Shared": ".language.families",
    "Model": ".language.model", "States": ".language.model", "Weights": ".language.model",
    "Discrete": ".language.spaces", "Real": ".language.spaces",
    "LinearGaussian": ".language.structured", "Mixture": ".language.structured",
    "MultivariateNormal": ".language.structured", "Multinomial": ".language.structured",
    "FABPS": ".estimator", "Sequences": ".estimator",
    "fit": ".api", "load_data": ".api", "load_model": ".api", "simulate": ".api",
    "FitResult": ".result", "read_result": ".result", "load_result": ".persist",
    "ActionForecast": ".inference", "Decoder": ".inference", "Decoding": ".inference",
    "Agent": ".agent", "AgentBatch": ".agent", "Environment": ".agent",
    "Evaluation": ".agent", "evaluate": ".agent", "evaluate_oracle": ".agent",
    "evaluate_offline": ".offline", "OfflineEvaluation": ".offline",
    "fit_bic": ".baselines", "fit_cv": ".baselines",
}

__all__ = sorted(_EXPORTS)


class _Package(types.ModuleType):
    """This package's module type: a public name always means the exported object.

    ``fabdsl.simulate`` is both a submodule and the function `fabdsl.api.simulate`; the
    import system binds a submodule on its package when it is first imported, which would
    hide the function. Exported names are therefore never rebound to a submodule."""

    def __setattr__(self, name, value):
        if name in _EXPORTS and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fabdsl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


sys.modules[__name__].__class__ = _Package
