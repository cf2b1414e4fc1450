"""Files written in one step: beside their name first, then renamed into place.

A process ended while it writes (Ctrl-C, a killed worker, a full disk) then leaves no half-written file
that could be read as a result: the summary, the report's PNG, a salvaged recording.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from pathlib import Path

#: What a file written in one step is named until it is whole.
PARTIAL_SUFFIX = ".partial"


def partial_path(path: Path) -> Path:
    """Where a file written in one step is written first, beside ``path``.

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    Path
        ``path`` with :data:`PARTIAL_SUFFIX` added to its name.
    """
    return path.with_name(path.name + PARTIAL_SUFFIX)


def write_whole(path: Path, write: Callable[[Path], object]) -> None:
    """Have ``write`` write the file at :func:`partial_path`, then rename it to ``path``.

    Parameters
    ----------
    path : Path
        The file.
    write : callable
        Writes the whole file at the path it is given.

    Raises
    ------
    OSError
        When it cannot be written (the partial file is then removed); ``filename`` is ``path``.
    """
    partial = partial_path(path)
    try:
        write(partial)
        os.replace(partial, path)
    except OSError as error:
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)
        raise OSError(error.errno, error.strerror, str(path)) from error
