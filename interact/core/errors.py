"""Error types raised at the package boundaries, one per boundary.

Every error a user can cause (a bad file, field, argument or output path) is a ``UserError``: the CLI prints its
message as one line and exits 2 (``interact.cli_errors``). The boundaries and their types:

================  ===========================================================================
boundary          error
================  ===========================================================================
scene             ``InvalidSceneError`` (a scene file or an in-memory scene; names field and value)
import            ``interact.io.SceneImportError`` (CommonRoad / AV2; names file and problem)
checkpoint        ``interact.prediction.smart.checkpoint.CheckpointError`` (names file and problem)
CLI arguments     ``UsageError`` (names the option and its value)
output paths      ``OutputPathError`` (names the path and why it cannot be written)
================  ===========================================================================
"""

from __future__ import annotations


def _short(value: object, limit: int = 120) -> str:
    """``repr(value)`` cut to ``limit`` characters; repr also escapes what a terminal cannot print (lone
    surrogates, control characters), so the message is always printable."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class UserError(Exception):
    """Base of the errors a user's input causes (not a defect of this package): the CLI prints one line, exit 2."""


class InvalidSceneError(UserError, ValueError):
    """A scene (or scene file) is not usable by the planner.

    Always names the offending field and its value, e.g.
    ``InvalidSceneError("ego.x", nan, "must be finite")`` renders as
    ``invalid scene: ego.x = nan: must be finite``.
    """

    def __init__(self, field: str, value: object, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"invalid scene: {field} = {_short(value)}: {reason}")


class UsageError(UserError, ValueError):
    """A command-line argument is not acceptable: ``option`` (e.g. ``--repeat``), its ``value`` and why."""

    def __init__(self, option: str, value: object, reason: str):
        self.option = option
        self.value = value
        self.reason = reason
        super().__init__(f"{option} {_short(value)}: {reason}")


class OutputPathError(UserError, OSError):
    """An output path cannot be used: a missing or read-only folder, a file where a folder belongs, or a
    benchmark output folder locked by another run or holding results of an earlier one."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __str__(self) -> str:  # OSError's own str would show the errno tuple
        return f"{self.path}: {self.problem}"
