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

TERM_LEGEND = (
    "at-fault: no at-fault collision; DAC: drivable-area compliance; direction: driving-direction compliance; "
    "moving: ego is making progress; passes: passes the obstacle; progress: progress along the expert route; "
    "TTC: time to collision within bound; comfort: ego is comfortable; speed-lim: speed-limit compliance; "
    "lane-chg: lane changes to goal (interPlan); mult: mean product of the multiplicative terms; weighted: mean "
    "weighted average of the other terms; score: mean of mult x weighted per run (a failed run scores 0)."
)
"""What each short header means, printed under every table that uses them."""


def term_header(column: str) -> str:
    """The short header of a results column (the column itself when it has none)."""
    return TERM_HEADERS.get(column, column)
