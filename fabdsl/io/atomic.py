"""Writing output files whole or not at all, and only where an output belongs.

The output policy (docs/file-formats.md, "Output files"):

- only regular files are written: a target that exists must be a regular file, so a
  folder, a device (``/dev/full``), a FIFO or a socket is refused, and so is a symbolic
  link (it is not followed: replacing it would turn the link into a file, and writing
  through it would write somewhere the command line does not name);
- an output that is one of the command's inputs (the same path, or the same file by
  another name: `os.path.samefile`) is refused, so that a typo cannot destroy the data,
  the model or the parameters;
- the bytes go to a temporary file in the target's folder, which is renamed over the
  target (`os.replace`, atomic on POSIX), so a reader sees the old file or the new one;
- an interrupt removes the temporary file and writes nothing (`fabdsl.interrupt`).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import stat
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from .. import interrupt
from ..errors import FabdslError


def check_target(path: str | Path, what: str = "output file",
                 inputs: Iterable[tuple[str, str | Path]] = (),
                 suffix: str | None = None) -> Path:
    """Refuse an output `path` the policy forbids; returns it as a Path.

    Parameters
    ----------
    path
        The output file.
    what
        What the file is, for messages ("result file").
    inputs
        ``(description, path)`` of every file the command reads ("data file", ...).
    suffix
        The suffix the file's format has (".npz"), which its name must end with: a data
        file named ``logs.csv`` would be read back as a table.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise FabdslError(f"{what} {path} cannot be written: the folder {directory} does not "
                          f"exist")
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        info = None
    except OSError as exc:
        raise FabdslError(f"{what} {path} cannot be written: {exc.strerror or exc}") from None
    if info is not None:
        if stat.S_ISLNK(info.st_mode):
            raise FabdslError(f"{what} {path} is a symbolic link (to {os.readlink(path)}); "
                              f"links are not followed: name the file itself")
        if stat.S_ISDIR(info.st_mode):
            raise FabdslError(f"{what} {path} is a folder")
        if not stat.S_ISREG(info.st_mode):
            raise FabdslError(f"{what} {path} is not a regular file (a device, FIFO or "
                              f"socket); only regular files are written")
    for description, source in inputs:
        if source is not None and _same(path, Path(source)):
            raise FabdslError(f"{what} {path} is the {description} {source}; writing it "
                              f"would overwrite an input: choose another name")
    if suffix is not None and path.suffix.lower() != suffix:  # after what is worse
        raise FabdslError(f"{what} {path}: it is written in the {suffix} format, so its name "
                          f"must end with {suffix} (for example {path.with_suffix(suffix)})")
    return path


def _same(a: Path, b: Path) -> bool:
    if os.path.abspath(a) == os.path.abspath(b) or a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return False


def write_atomic(path: str | Path, write: Callable, what: str = "output file",
                 inputs: Iterable[tuple[str, str | Path]] = ()) -> None:
    """Call ``write(file_object)`` on a temporary binary file, then rename it to `path`.

    The target is checked against the output policy (`check_target`) first."""
    path = check_target(path, what, inputs)
    directory = path.parent if str(path.parent) else Path(".")
    tmp = None
    try:
        with interrupt.deferred():  # created and registered together
            fh = tempfile.NamedTemporaryFile("wb", dir=directory, prefix=f".{path.name}.",
                                             suffix=".tmp", delete=False)
            tmp = fh.name
            interrupt.register(tmp)
        with fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # as a plain open() would: mkstemp makes it 0600
        with interrupt.deferred():  # renamed and recorded together
            check_target(path, what)  # the target may have changed while we wrote
            os.replace(tmp, path)
            interrupt.committed(tmp, path)
            tmp = None
    except OSError as exc:
        raise FabdslError(f"{what} {path} cannot be written: {exc.strerror or exc}") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            interrupt.discard(tmp)


def write_json(path: str | Path, obj, what: str = "output file",
               inputs: Iterable[tuple[str, str | Path]] = ()) -> None:
    """Write `obj` as JSON (``json.dumps(obj, indent=1)``), atomically (`write_atomic`)."""
    text = json.dumps(obj, indent=1)  # before the file: an unserialisable obj writes nothing
    write_atomic(path, lambda fh: fh.write(text.encode()), what=what, inputs=inputs)


def write_npz(path: str | Path, arrays: dict, what: str = "output file",
              inputs: Iterable[tuple[str, str | Path]] = ()) -> None:
    """Write `arrays` as an .npz archive (``np.savez``), atomically (`write_atomic`)."""
    import numpy as np  # here: the command line imports this module before numpy

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, lambda fh: fh.write(buf.getvalue()), what=what, inputs=inputs)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
