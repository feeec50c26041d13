"""fabdsl: a modeling language for Factorized Asymptotic Bayesian Policy Search on POMDPs.

Declare a model (states, spaces, families, reward, discount) with the names exported here,
then fit it with `fit` or the ``fabdsl`` command line.
"""

from .errors import DataError, FabdslError, ModelError
from .language.constraints import positive, real, simplex, unit_interval
from .language.dynamics import FixedInitial, Learned, NearestRank, Tabular, Uniform
from .language.families import Categorical, Family, Free, Laplace, Normal, free
from .language.model import Model, States, Weights
from .language.spaces import Discrete, Real
from .language.structured import LinearGaussian, Mixture

__version__ = "0.1.0"

__all__ = [
    "Categorical", "DataError", "Discrete", "FabdslError", "Family", "FixedInitial", "Free",
    "Laplace", "Learned", "LinearGaussian", "Mixture", "Model", "ModelError", "NearestRank",
    "Normal", "Real", "States", "Tabular", "Uniform", "Weights", "free", "positive", "real",
    "simplex", "unit_interval",
]

from .api import FABPS, fit, load_data, load_model, simulate  # noqa: E402
from .result import FitResult, read_result  # noqa: E402

__all__ += ["FABPS", "FitResult", "fit", "load_data", "load_model", "read_result", "simulate"]

from .agent import (  # noqa: E402
    Agent,
    AgentBatch,
    Environment,
    Evaluation,
    evaluate,
    evaluate_oracle,
)
from .baselines import fit_bic, fit_cv  # noqa: E402

__all__ += ["Agent", "AgentBatch", "Environment", "Evaluation", "evaluate", "evaluate_oracle",
            "fit_bic", "fit_cv"]
