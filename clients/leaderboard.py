"""Bench2Drive's success rule, shared by the simulator's result writer (`clients/sim/results.py`) and the offline
toolkit's reader (`bluevla.models.toolkit.outcomes`), so both count a route's success the same way.

A route succeeds when its leaderboard status is Completed or Perfect and every infraction list is empty except
min-speed ones, which Bench2Drive neither penalises nor counts against success.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

SUCCESS_STATUSES: tuple[str, ...] = ("Completed", "Perfect")
IGNORED_FOR_SUCCESS: tuple[str, ...] = ("min_speed_infractions",)


def is_success(status: str, infractions: Mapping[str, Sequence[str]]) -> bool:
    """Bench2Drive success of one route record: `status` and `infractions` (kind → messages) as the file has them."""
    if status not in SUCCESS_STATUSES:
        return False
    return not any(messages for kind, messages in infractions.items() if kind not in IGNORED_FOR_SUCCESS)
