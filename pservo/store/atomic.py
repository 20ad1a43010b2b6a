"""Files written whole or not at all (figures, exports, C sources).

:func:`write_atomic` writes to a temporary name in the target's folder and
renames it over the target only once it is complete (``os.replace`` is atomic
on POSIX), so that a full disk, an I/O error or an interrupt never leaves a
0-byte or truncated file under the target's name, nor replaces a good one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

from pservo.errors import BadInput


def write_atomic(path: Path, write: Callable[[Path], None], what: str = "") -> Path:
    """``write(tmp)`` writes the whole file to ``tmp``; it then becomes ``path``.
    An OSError is BadInput ``cannot write WHAT PATH: cause``; nothing is left."""
    path = Path(path)
    label = f"{what} {path}" if what else str(path)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise BadInput(f"cannot write {label}: {exc.strerror or exc}") from None
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:  # on disk before the name says it is there
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise BadInput(f"cannot write {label}: {exc.strerror or exc}") from None
        raise
    return path
