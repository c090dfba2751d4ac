"""Language-impact categories: exact binomial tail, threshold and sign-test rules, a 3-seed outcome set."""

from __future__ import annotations

from fractions import Fraction

import pytest

from bluevla.models.toolkit.impact import (
    analyze_impact,
    binomial_upper_tail,
    sign_test_category,
    success_rate_delta,
    threshold_category,
)

from outcome_builders import seed_outcomes, write_manifest


def test_binomial_tail_by_hand():
    assert binomial_upper_tail(7, 9) == (36 + 9 + 1) / 512  # C(9,7) + C(9,8) + C(9,9) over 2^9
    assert binomial_upper_tail(4, 5) == pytest.approx(6 / 32)
    assert binomial_upper_tail(0, 4) == 1.0 and binomial_upper_tail(5, 4) == 0.0
    assert binomial_upper_tail(3, 6) == pytest.approx(42 / 64)


def test_threshold_rule_is_strict_and_exact():
    assert threshold_category(Fraction(1, 3)) == "helpful"
    assert threshold_category(Fraction(-1, 3)) == "harmful"
    assert threshold_category(Fraction(0)) == "neutral"
    # 4/10 − 3/10 is exactly 0.1: neutral, although 0.4 − 0.3 in floating point is 0.10000000000000003
    assert 0.4 - 0.3 > 0.1
    assert threshold_category(Fraction(4, 10) - Fraction(3, 10)) == "neutral"
    assert threshold_category(Fraction(-1, 10)) == "neutral"


def test_success_rate_delta_is_exact():
    assert success_rate_delta(2, 3, 1, 3) == Fraction(1, 3)
    assert success_rate_delta(4, 10, 3, 10) == Fraction(1, 10)  # exactly τ, not 0.10000000000000003
    assert success_rate_delta(1, 2, 2, 3) == Fraction(-1, 6)  # unequal sample counts: mean per mode
    assert success_rate_delta(0, 1, 1, 1) == -1
    with pytest.raises(ValueError, match="both modes"):
        success_rate_delta(1, 1, 0, 0)


def test_sign_test_rule():
    assert sign_test_category(0, 0) == "neutral"  # no discordant pair
    assert sign_test_category(3, 0) == "helpful"  # P(X >= 3 | 3) = 1/8 < 0.15
    assert sign_test_category(2, 0) == "neutral"  # 1/4
    assert sign_test_category(0, 3) == "harmful"
    assert sign_test_category(4, 1) == "neutral"  # 6/32 = 0.1875
    assert sign_test_category(4, 1, alpha=0.2) == "helpful"


@pytest.fixture()
def three_seed_manifest(tmp_path):
    """Routes by design: 1 helpful, 2 neutral, 3 harmful, 4 helpful by threshold only, 5 language-only."""
    language = [{"1": True, "2": True, "3": False, "4": True, "5": True},
                {"1": True, "2": True, "3": False, "4": True, "5": True},
                {"1": True, "2": True, "3": False, "4": False, "5": True}]
    direct = [{"1": False, "2": True, "3": True, "4": True},
              {"1": False, "2": True, "3": True, "4": False},
              {"1": False, "2": True, "3": False, "4": False}]
    runs = [seed_outcomes(tmp_path, "language", s, outcome, rep=s) for s, outcome in enumerate(language)]
    runs += [seed_outcomes(tmp_path, "direct", s, outcome) for s, outcome in enumerate(direct)]
    runs.append(seed_outcomes(tmp_path, "gate", 0, {"1": False, "2": False, "3": False, "4": False}))  # ignored
    return write_manifest(tmp_path / "manifest.json", runs)


def test_three_seed_outcome_set(three_seed_manifest):
    report = analyze_impact(three_seed_manifest)
    routes = report["routes"]
    # the first language run (seed 0) spells the ids "_rep0"; seeds 1 and 2 ("_rep1", "_rep2") are the same routes
    assert sorted(routes) == ["RouteScenario_1_rep0", "RouteScenario_2_rep0", "RouteScenario_3_rep0",
                              "RouteScenario_4_rep0"]
    r1, r2, r3, r4 = (routes[f"RouteScenario_{k}_rep0"] for k in "1234")
    fields = ("threshold", "sign_test", "delta", "n_plus", "n_minus")
    assert tuple(r1[f] for f in fields) == ("helpful", "helpful", 1.0, 9, 0)
    assert tuple(r2[f] for f in fields) == ("neutral", "neutral", 0.0, 0, 0)
    assert (r3["threshold"], r3["sign_test"], r3["n_plus"], r3["n_minus"]) == ("harmful", "harmful", 0, 6)
    assert r3["delta"] == pytest.approx(-2 / 3)
    assert (r4["threshold"], r4["sign_test"], r4["n_plus"], r4["n_minus"]) == ("helpful", "neutral", 4, 1)
    assert r4["p_helpful"] == pytest.approx(6 / 32)
    assert r1["n_language"] == 3 and r1["n_direct"] == 3  # the gate run is not a sample
    summary = report["summary"]
    assert summary["threshold"]["percent"] == {"helpful": 50.0, "neutral": 25.0, "harmful": 25.0}
    assert summary["sign_test"]["percent"] == {"helpful": 25.0, "neutral": 50.0, "harmful": 25.0}
    assert summary["sign_test"]["routes"]["neutral"] == ["RouteScenario_2_rep0", "RouteScenario_4_rep0"]
    assert summary["agreement"] == pytest.approx(0.75)
    assert summary["unscored_routes"] == {"RouteScenario_5_rep0": "no direct-mode run"}


def test_impact_needs_both_modes(tmp_path):
    runs = [seed_outcomes(tmp_path, "language", 0, {"1": True})]
    with pytest.raises(ValueError, match="both a language-mode and a direct-mode"):
        analyze_impact(write_manifest(tmp_path / "m.json", runs))
