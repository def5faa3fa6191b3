"""Typed exceptions. Every user-facing failure is one of these; the CLI prints str(err) on one line, exit 2."""

from __future__ import annotations


class ScflowError(Exception):
    """Base class of all errors scflow raises on purpose."""


class InputError(ScflowError, ValueError):
    """Bad user input: a file, row or field that cannot be used. The message names it and the problem."""

    def __init__(self, where: str, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


class MeshError(InputError):
    """A mesh that cannot be loaded or used (no faces, NaN vertices, metre scale, ...)."""


class BopFormatError(InputError):
    """A malformed BOP file (JSON, CSV, PNG) or dataset layout."""


class CheckpointError(InputError):
    """A checkpoint that is missing, truncated, unsafe, of another architecture or for other objects."""


class RenderError(ScflowError):
    """The rendering backend could not be created or failed."""


class TrainingError(ScflowError):
    """Training stopped on purpose (non-finite loss); the message names the step and the kept checkpoint."""
