"""Bench2Drive's success rule, the one both the sim's result writer and the toolkit's reader use."""

from __future__ import annotations

from bluevla.clients.leaderboard import is_success


def test_success_needs_a_completed_status_and_no_counted_infraction():
    clean = {"collisions_vehicle": (), "min_speed_infractions": ("Average speed is 50% of ...",)}
    assert is_success("Completed", clean)  # min-speed infractions do not count
    assert is_success("Perfect", clean)
    assert is_success("Completed", {})
    assert not is_success("Completed", {**clean, "outside_route_lanes": ("went outside ...",)})
    assert not is_success("Completed", {"red_light": ["Agent ran a red light 12 at (x=1.0, y=2.0, z=0.0)"]})
    assert not is_success("Failed - Agent timed out", clean)
    assert not is_success("Failed", {})
    assert not is_success("completed", {})  # the leaderboard's spelling exactly


def test_lists_and_tuples_of_messages_count_alike():
    # the sim writes lists (JSON), the toolkit reads them into tuples
    assert is_success("Completed", {"collisions_layout": [], "route_dev": ()})
    assert not is_success("Perfect", {"collisions_layout": ["hit a fence"]})
    assert not is_success("Perfect", {"route_dev": ("deviated",)})
