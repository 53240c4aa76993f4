"""Small statistics for episode summaries: Wilson score intervals and means that allow "no data"."""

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
