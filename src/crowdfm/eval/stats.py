"""Small statistics for episode summaries: Wilson score intervals, the exact McNemar test of paired outcomes,
and means and medians that allow "no data"."""

from __future__ import annotations

import math
from collections.abc import Iterable

from crowdfm.errors import CrowdFMError

Z95 = 1.959963984540054
"""the two-sided 95 % standard-normal quantile"""


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion successes / trials.

    Closed form: centre (k + z^2/2) / (n + z^2), half-width z sqrt(k (n - k) / n + z^2 / 4) / (n + z^2).
    With no trials there is no information: (0.0, 1.0).
    """
    if not (isinstance(trials, int) and trials >= 0):
        raise CrowdFMError(f"trials must be a non-negative integer, got {trials!r}")
    if not (isinstance(successes, int) and 0 <= successes <= trials):
        raise CrowdFMError(f"successes must be an integer in [0, trials={trials}], got {successes!r}")
    if not (math.isfinite(z) and z > 0):
        raise CrowdFMError(f"z must be a positive number, got {z!r}")
    if trials == 0:
        return 0.0, 1.0
    n, k, z2 = trials, successes, z * z
    centre = (k + z2 / 2) / (n + z2)
    half = z * math.sqrt(k * (n - k) / n + z2 / 4) / (n + z2)
    # the bounds are exactly 0 at k = 0 and exactly 1 at k = n; say so rather than trust the rounding
    return (0.0 if k == 0 else centre - half), (1.0 if k == n else centre + half)


def mean_or_none(values: Iterable[float | None]) -> float | None:
    """Mean of the values that are not None; None when there are none (JSON null)."""
    kept = [float(v) for v in values if v is not None]
    return sum(kept) / len(kept) if kept else None


def median_or_none(values: Iterable[float | None]) -> float | None:
    """Median of the values that are not None (mean of the middle two for an even count); None when there are none."""
    kept = sorted(float(v) for v in values if v is not None)
    if not kept:
        return None
    mid = len(kept) // 2
    return kept[mid] if len(kept) % 2 else (kept[mid - 1] + kept[mid]) / 2


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes.

    `only_a`: pairs where A succeeded and B did not; `only_b`: the reverse (the concordant pairs carry no
    information). Under H0 each discordant pair is A's with probability 1/2, so with n = only_a + only_b and
    k = min(only_a, only_b): p = min(1, 2 * sum_{i <= k} C(n, i) / 2^n), computed in exact integer arithmetic;
    p = 1 without discordant pairs.
    """
    for name, v in (("only_a", only_a), ("only_b", only_b)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise CrowdFMError(f"{name} must be a non-negative integer, got {v!r}")
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1))
    return min(1.0, 2 * tail / 2**n)


def paired_mcnemar(a: dict[int, bool], b: dict[int, bool]) -> dict:
    """Exact McNemar of A against B on the keys (episode seeds) both have: {"pairs", "only_a", "only_b", "p"}."""
    common = sorted(set(a) & set(b))
    only_a = sum(bool(a[s]) and not b[s] for s in common)
    only_b = sum(bool(b[s]) and not a[s] for s in common)
    return {"pairs": len(common), "only_a": only_a, "only_b": only_b, "p": mcnemar_exact(only_a, only_b)}
