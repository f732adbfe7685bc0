"""Input errors that name the file, the field and what was expected."""
from __future__ import annotations


class SceneError(ValueError):
    """Bad input. ``str(err)`` is one line: ``FILE: FIELD: expected ... (got ...)``."""

    def __init__(self, path: str, field: str, expected: str, got: str | None = None):
        self.path, self.field, self.expected, self.got = str(path), field, expected, got
        msg = f"{self.path}: {field}: expected {expected}"
        if got is not None:
            msg += f" (got {got})"
        super().__init__(msg)
