"""The exceptions of sapa_filter.

Every failure of a call is a :class:`SapaError`; its subclass says whose fault it is. A call
that raises leaves nothing at its ``output`` (and ``audit``) path, as the command line does.
"""

from __future__ import annotations

import os


class SapaError(Exception):
    """A sapa_filter call failed. ``message`` is the command line's message; ``file``, ``row``
    and ``column`` say where, when the failure has a place (else None)."""

    def __init__(
        self,
        message: str,
        *,
        file: str | os.PathLike[str] | None = None,
        row: int | None = None,
        column: str | None = None,
        signal: int | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.file = None if file is None else os.fspath(file)
        self.row = row
        self.column = column
        self.signal = signal


class InputError(SapaError):
    """Bad input: a value at a file, row and column (``row`` and ``column`` set), or a whole file
    that cannot be read, has the wrong schema, or (as an output) already exists."""


class ModelError(SapaError):
    """A model bundle that is missing, malformed or does not fit the data, or ONNX Runtime that
    cannot be loaded or fails to run a model."""


class UsageError(SapaError, ValueError):
    """Arguments that are unknown, out of range or contradict each other."""


class TrainingError(SapaError):
    """Training a model (``fit``, the defenders of ``audit`` and ``defend``) failed."""


class Interrupted(SapaError):
    """The run was asked to stop (``signal``) and removed what it had written. Ctrl-C in Python
    raises :class:`KeyboardInterrupt` instead, as everywhere in Python."""


__all__ = [
    "SapaError",
    "InputError",
    "ModelError",
    "UsageError",
    "TrainingError",
    "Interrupted",
]
