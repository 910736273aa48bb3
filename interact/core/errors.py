"""Error types raised at the package boundaries."""

from __future__ import annotations


class InvalidSceneError(ValueError):
    """A scene (or scene file) is not usable by the planner.

    Always names the offending field and its value, e.g.
    ``InvalidSceneError("ego.x", nan, "must be finite")`` renders as
    ``invalid scene: ego.x = nan: must be finite``.
    """

    def __init__(self, field: str, value: object, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        text = repr(value)
        if len(text) > 120:
            text = text[:117] + "..."
        super().__init__(f"invalid scene: {field} = {text}: {reason}")
