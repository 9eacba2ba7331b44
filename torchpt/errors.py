"""One error hierarchy for the whole package.

Every error a user can cause derives from :class:`TorchptError`, so the CLI can
print it as one line instead of a traceback.
"""

from __future__ import annotations

from pathlib import Path


class TorchptError(Exception):
    """Base class of every error torchpt raises on bad input."""


class ShapeError(TorchptError, ValueError):
    """A tensor has the wrong shape, dtype or device. The message gives expected vs actual."""


class SceneError(TorchptError):
    """A scene file (or scene description) is invalid.

    The message names the file, the line (when known) and the problem, e.g.
    ``scenes/box.txt:12: unknown keyword 'REFLX' in MATERIAL 1``.
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.problem = message
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class ConfigError(TorchptError):
    """A settings file or command-line override is invalid (unknown key, bad value)."""


class TensorFileError(TorchptError):
    """A tensor file (safetensors) that is missing, malformed or inconsistent with its
    header. The message names the file and the offending tensor or key."""
