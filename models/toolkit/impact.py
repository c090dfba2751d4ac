"""Language-impact analysis: is language helpful, neutral or harmful on each route (BLUE; docs/design.md)?

Per route, over the runs of a manifest (each record of a language-mode or direct-mode run is one sample; gate-mode
runs are not used here):
- threshold method: Δ = mean SR_lang − mean SR_direct; helpful if Δ > margin (0.1), harmful if Δ < −margin,
  else neutral. Δ is compared exactly (as a fraction), so 0.6 − 0.5 is not taken for just under 0.1.
- sign test: over all n_lang × n_direct cross-seed pairs, n+ = pairs where language succeeds and direct fails,
  n− the reverse. One-sided exact binomial under Binomial(n+ + n−, 1/2): helpful if P(X ≥ n+) < α (0.15),
  harmful if P(X ≥ n−) < α, else neutral; no discordant pair → neutral.
A route without samples in both modes is listed as unscored, never given a category.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

from bluevla.models.toolkit.outcomes import load_manifest, load_results

CATEGORIES: tuple[str, ...] = ("helpful", "neutral", "harmful")
METHODS: tuple[str, ...] = ("threshold", "sign_test")
DEFAULT_MARGIN = Fraction(1, 10)  # threshold method's |Δ| margin
DEFAULT_ALPHA = 0.15  # sign test's one-sided significance level


def binomial_upper_tail(k: int, n: int) -> float:
    """P(X ≥ k) for X ~ Binomial(n, 1/2), exactly: Σ_{i=k..n} C(n, i) / 2^n."""
    if n < 0:
        raise ValueError(f"n: must be >= 0, got {n}")
    if k <= 0:
        return 1.0
    if k > n:
        return 0.0
    return float(Fraction(sum(math.comb(n, i) for i in range(k, n + 1)), 2**n))


def success_rate_delta(lang_successes: int, n_lang: int, direct_successes: int, n_direct: int) -> Fraction:
    """Δ = mean SR_lang − mean SR_direct of one route, exactly; every record is one 0/1 sample (for paired seeds
    this is the mean over seeds of SR_lang − SR_direct). The route label (`labels.py`) and the threshold method
    use it."""
    if n_lang < 1 or n_direct < 1:
        raise ValueError(f"a route needs samples in both modes, got {n_lang} language and {n_direct} direct")
    return Fraction(lang_successes, n_lang) - Fraction(direct_successes, n_direct)


def threshold_category(delta: Fraction, margin: Fraction = DEFAULT_MARGIN) -> str:
    if delta > margin:
        return "helpful"
    if delta < -margin:
        return "harmful"
    return "neutral"


def sign_test_category(n_plus: int, n_minus: int, alpha: float = DEFAULT_ALPHA) -> str:
    n = n_plus + n_minus
    if n == 0:
        return "neutral"
    if binomial_upper_tail(n_plus, n) < alpha:
        return "helpful"
    if binomial_upper_tail(n_minus, n) < alpha:
        return "harmful"
    return "neutral"


@dataclass(frozen=True)
class RouteImpact:
    route_id: str  # as the result files spell it (first spelling met, in manifest order)
    route_key: str
    lang_successes: int  # successful language-mode samples
    n_lang: int  # language-mode samples (records)
    direct_successes: int
    n_direct: int
    margin: Fraction = DEFAULT_MARGIN
    alpha: float = DEFAULT_ALPHA

    @property
    def delta(self) -> Fraction:
        return success_rate_delta(self.lang_successes, self.n_lang, self.direct_successes, self.n_direct)

    @property
    def n_plus(self) -> int:  # pairs: language succeeds, direct fails
        return self.lang_successes * (self.n_direct - self.direct_successes)

    @property
    def n_minus(self) -> int:  # pairs: language fails, direct succeeds
        return (self.n_lang - self.lang_successes) * self.direct_successes

    def to_json(self) -> dict[str, Any]:
        n = self.n_plus + self.n_minus
        return {
            "threshold": threshold_category(self.delta, self.margin),
            "sign_test": sign_test_category(self.n_plus, self.n_minus, self.alpha),
            "delta": float(self.delta),
            "n_plus": self.n_plus,
            "n_minus": self.n_minus,
            "p_helpful": binomial_upper_tail(self.n_plus, n) if n else None,  # P(X >= n+)
            "p_harmful": binomial_upper_tail(self.n_minus, n) if n else None,  # P(X >= n-)
            "route_key": self.route_key,
            "sr_language": self.lang_successes / self.n_lang,
            "sr_direct": self.direct_successes / self.n_direct,
            "n_language": self.n_lang,
            "n_direct": self.n_direct,
        }


def collect_samples(manifest_path: str | Path) -> tuple[dict[str, dict[str, list[bool]]], dict[str, str]]:
    """route key → {"language": [success, …], "direct": [...]} and route key → the files' spelling."""
    samples: dict[str, dict[str, list[bool]]] = {}
    spelling: dict[str, str] = {}
    for run in load_manifest(manifest_path):
        if run.mode == "gate":
            continue
        for record in load_results(run.results).records:
            spelling.setdefault(record.route_key, record.route_id)
            samples.setdefault(record.route_key, {"language": [], "direct": []})[run.mode].append(record.success)
    return samples, spelling


def analyze_impact(
    manifest_path: str | Path, margin: float | Fraction = DEFAULT_MARGIN, alpha: float = DEFAULT_ALPHA
) -> dict[str, Any]:
    """The `analyze impact` report: {"routes": {ROUTE_ID: {...}}, "summary": {...}}."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"--alpha: must be in (0, 1), got {alpha}")
    margin = margin if isinstance(margin, Fraction) else Fraction(str(margin))  # 0.1 means exactly 1/10
    if margin < 0:
        raise ValueError(f"--margin: must be >= 0, got {float(margin)}")
    samples, spelling = collect_samples(manifest_path)
    routes: dict[str, dict[str, Any]] = {}
    unscored: dict[str, str] = {}
    for key in sorted(samples, key=lambda k: (0, int(k), "") if k.isdigit() else (1, 0, k)):
        lang, direct = samples[key]["language"], samples[key]["direct"]
        if not lang or not direct:
            unscored[spelling[key]] = "no language-mode run" if not lang else "no direct-mode run"
            continue
        impact = RouteImpact(spelling[key], key, sum(lang), len(lang), sum(direct), len(direct), margin, alpha)
        routes[spelling[key]] = impact.to_json()
    if not routes:
        raise ValueError(f"{manifest_path}: no route has both a language-mode and a direct-mode result")
    summary: dict[str, Any] = {"n_routes": len(routes), "margin": float(margin), "alpha": alpha}
    for method in METHODS:
        lists = {c: [r for r, v in routes.items() if v[method] == c] for c in CATEGORIES}
        summary[method] = {
            "percent": {c: 100.0 * len(lists[c]) / len(routes) for c in CATEGORIES},
            "count": {c: len(lists[c]) for c in CATEGORIES},
            "routes": lists,
        }
    summary["agreement"] = sum(v["threshold"] == v["sign_test"] for v in routes.values()) / len(routes)
    summary["unscored_routes"] = unscored
    return {"routes": routes, "summary": summary}


def format_impact(report: dict[str, Any]) -> str:
    """Table 9's shape (method × helpful / neutral / harmful, percent of routes), then the route lists."""
    summary = report["summary"]
    lines = [f"{'method':<12} {'helpful %':>10} {'neutral %':>10} {'harmful %':>10}   ({summary['n_routes']} routes)"]
    for method in METHODS:
        pct = summary[method]["percent"]
        lines.append(f"{method:<12} " + " ".join(f"{pct[c]:>10.1f}" for c in CATEGORIES))
    lines.append(f"agreement between methods: {100.0 * summary['agreement']:.1f}% of routes")
    for method in METHODS:
        for category in ("helpful", "harmful"):
            listed = summary[method]["routes"][category]
            lines.append(f"{method} {category} ({len(listed)}): {' '.join(listed) if listed else '-'}")
    if summary["unscored_routes"]:
        lines.append(f"unscored (need both modes): {' '.join(summary['unscored_routes'])}")
    return "\n".join(lines)


__all__ = [
    "RouteImpact",
    "analyze_impact",
    "binomial_upper_tail",
    "format_impact",
    "sign_test_category",
    "success_rate_delta",
    "threshold_category",
]
