"""Timing helpers shared by the benchmarks (run as `python bench/X.py`, so `from timing import ...` resolves here)."""

from __future__ import annotations

import time

import numpy as np


def sample_ms(fn, repeats: int, warmup: int = 3, clock=time.perf_counter) -> np.ndarray:
    """Wall (or `clock`) times of `repeats` calls of fn() after `warmup` untimed calls, in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return np.asarray(times) * 1e3


def median_ms(fn, repeats: int, warmup: int = 3, clock=time.perf_counter) -> float:
    return float(np.median(sample_ms(fn, repeats, warmup, clock)))
