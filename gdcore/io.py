"""Atomic file output: a file a run claims it wrote is complete or absent, never half-written."""
from __future__ import annotations

import json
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


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_path`)."""
    tmp, commit = atomic_path(path)
    try:
        with open(tmp, "w") as f:
            f.write(text)
        commit()
    except BaseException:  # a failed write leaves the old file and no temporary beside it
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _json_default(o):
    """NumPy scalars and arrays as JSON numbers / lists (duck-typed: no NumPy import here);
    anything else as its string."""
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    return str(o)


def write_json_atomic(path: str | os.PathLike, data, *, indent: int = 2) -> None:
    """``data`` as JSON (NumPy values converted) written atomically to ``path``."""
    write_text_atomic(path, json.dumps(data, indent=indent, default=_json_default))
