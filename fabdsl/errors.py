"""Errors that a user can cause and fix: the command line prints them without a traceback."""

from __future__ import annotations

import re


class FabdslError(Exception):
    """A mistake in a model file, a data file or an option, explained in one paragraph."""


class ModelError(FabdslError):
    """A model declaration that cannot be compiled."""


class DataError(FabdslError):
    """A data file that does not match the model or the data contract."""


class FabdslWarning(UserWarning):
    """Something a user should know that does not stop the run (an ignored data key)."""


def one_line(message: str) -> str:
    """`message` on one line: a library's text quoted in it (a parser's, a warning's) may
    hold line breaks, and an error or a warning is one line of standard error."""
    return re.sub(r"\s*\n\s*", " ", message.strip())
