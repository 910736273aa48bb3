"""Short column names of the closed-loop metrics, shared by the CLI's tables and the HTML report.

Standard library only: the CLI imports this module while it answers ``--help`` (no numpy, no matplotlib)."""

from __future__ import annotations

TERM_HEADERS: dict[str, str] = {
    "no_ego_at_fault_collisions": "at-fault",
    "drivable_area_compliance": "DAC",
    "driving_direction_compliance": "direction",
    "ego_is_making_progress": "moving",
    "passes_obstacle": "passes",
    "ego_progress_along_expert_route": "progress",
    "time_to_collision_within_bound": "TTC",
    "ego_is_comfortable": "comfort",
    "speed_limit_compliance": "speed-lim",
    "lane_changes_to_goal": "lane-chg",
    "multiplicative": "mult",
    "weighted": "weighted",
}
"""Results column -> short header (at most 9 characters, so tables need no truncation)."""

TERM_MEANINGS: dict[str, str] = {
    "no_ego_at_fault_collisions": "no at-fault collision",
    "drivable_area_compliance": "drivable-area compliance",
    "driving_direction_compliance": "driving-direction compliance",
    "ego_is_making_progress": "ego is making progress",
    "passes_obstacle": "passes the obstacle",
    "ego_progress_along_expert_route": "progress along the expert route",
    "time_to_collision_within_bound": "time to collision within bound",
    "ego_is_comfortable": "ego is comfortable",
    "speed_limit_compliance": "speed-limit compliance",
    "lane_changes_to_goal": "lane changes to goal (interPlan)",
    "multiplicative": "mean product of the multiplicative terms",
    "weighted": "mean weighted average of the other terms",
}
"""Results column -> what it means, in words."""


def term_header(column: str) -> str:
    """The short header of a results column (the column itself when it has none)."""
    return TERM_HEADERS.get(column, column)


def term_legend(columns) -> str:
    """One line explaining the short headers of ``columns`` (results column names) and the score."""
    parts = [f"{term_header(c)}: {TERM_MEANINGS[c]}" for c in columns if c in TERM_MEANINGS]
    return "; ".join([*parts, "score: mean of mult x weighted per run (a failed run scores 0)"]) + "."
