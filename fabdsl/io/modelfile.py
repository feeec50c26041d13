"""Loading a model file: a Python module that declares exactly one `fd.Model`.

A model file is Python code and runs when loaded; load only files you trust.
"""

from __future__ import annotations

import sys
import traceback
import types
from pathlib import Path

from ..errors import FabdslError, ModelError
from ..language.model import Model


def load_model_file(path: str | Path):
    """Import `path` and compile the one `Model` it declares at module level."""
    path = Path(path)
    where = f"model file {path}"
    if not path.exists():
        raise ModelError(f"{where}: no such file")
    if path.suffix != ".py" or not path.is_file():
        raise ModelError(f"{where}: expected a Python file ending in .py")
    try:
        source = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(f"{where}: cannot be read as UTF-8 Python source ({exc})") from None
    return load_model_source(source, where, path)


def load_model_source(source: str, where: str, path: str | Path | None = None):
    """Run a model file's text (read from `path`, if given) and compile its one `Model`.

    A cluster worker rebuilds a model this way from the text the coordinator read."""
    from ..compiler.model import compile_model

    here = str(Path(path).resolve()) if path is not None else where
    name = f"_fabdsl_model_{abs(hash(here))}"
    module = types.ModuleType(name)
    module.__file__ = here
    try:
        sys.modules[name] = module
        exec(compile(source, here, "exec"), module.__dict__)
    except FabdslError as exc:
        raise ModelError(f"{where}: {exc}") from None
    except SystemExit as exc:  # would end the command with its code, as if all went well
        raise ModelError(f"{where} called sys.exit({exc.code!r}) while loading; a model "
                         f"file declares a model and must not exit") from None
    except Exception as exc:
        tb = traceback.extract_tb(exc.__traceback__)
        line = next((f.lineno for f in reversed(tb) if f.filename == here), None)
        at = f" (line {line})" if line else ""
        raise ModelError(
            f"{where} failed to import{at}: {type(exc).__name__}: {exc}"
        ) from None
    finally:
        sys.modules.pop(name, None)
    models = [(k, v) for k, v in vars(module).items() if isinstance(v, Model)]
    if not models:
        raise ModelError(f"{where} declares no model: assign an fd.Model(...) at module level")
    if len(models) > 1:
        names = ", ".join(k for k, _ in models)
        raise ModelError(f"{where} declares {len(models)} models ({names}); declare exactly one")
    return compile_model(models[0][1], where=where, source=source)
