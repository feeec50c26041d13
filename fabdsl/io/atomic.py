"""Writing output files whole or not at all: a temporary file beside the target, renamed."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from ..errors import FabdslError


def write_atomic(path: str | Path, write: Callable, what: str = "output file") -> None:
    """Call ``write(file_object)`` on a temporary binary file, then rename it to `path`."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FabdslError(f"{what} {path}: the folder {directory} does not exist")
    tmp = None
    try:
        with tempfile.NamedTemporaryFile("wb", dir=directory, prefix=f".{path.name}.",
                                         suffix=".tmp", delete=False) as fh:
            tmp = fh.name
            write(fh)
        os.chmod(tmp, 0o666 & ~_umask())  # as a plain open() would: mkstemp makes it 0600
        os.replace(tmp, path)
    except OSError as exc:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        raise FabdslError(f"{what} {path} cannot be written: {exc.strerror or exc}") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
