"""Atomic file output: a file a run claims it wrote is complete or absent, never half-written."""
from __future__ import annotations

import os
import tempfile


def atomic_path(path: str | os.PathLike) -> tuple[str, callable]:
    """(temporary path beside ``path``, commit()) : write to the temp path, then commit()
    renames it over ``path`` so a crash never leaves a half-written file."""
    path = str(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=d)
    os.close(fd)

    def commit():
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)

    return tmp, commit
