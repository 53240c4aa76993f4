"""Where numbers were made: one record of the machine and the code for every benchmark, table and quality report.

`machine()` is the record (a JSON-ready dict, always the same keys); `load_average()` is the part that changes
during a run, for a script that also records the load at its end (under the key "load_average_end").
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
from pathlib import Path


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, rounded to 0.01 (None where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _commit() -> str | None:
    """crowdfm's git commit (short hash), None outside a git checkout or without git."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def cpu_model() -> str | None:
    """The first "model name" line of /proc/cpuinfo (Linux), None where it cannot be read."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name") and ":" in line:
                    return line.split(":", 1)[1].strip() or None
    except OSError:
        pass
    return None


def machine() -> dict:
    """Where the numbers were made.

    Keys: platform, processor, python, cpu_count, cpu_affinity (the cores this process may use, None where the OS
    does not say), load_average ([1, 5, 15 min], None where the OS has none), numpy, torch and torch_threads
    (torch's version and thread count now; None when torch is not imported: it is not imported for this),
    omp_num_threads (the environment variable, None when unset), crowdfm_commit (None outside a git checkout),
    cpu_model (the CPU's model name from /proc/cpuinfo, None where there is none: closed-loop episodes are chaotic,
    and the same code on another CPU model rounds floats differently and can end an episode differently) and time
    (UTC, ISO 8601).
    """
    import numpy as np

    torch = sys.modules.get("torch")
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on macOS / Windows
        affinity = None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": affinity,
        "load_average": load_average(),
        "numpy": np.__version__,
        "torch": getattr(torch, "__version__", None),  # torch is None when not imported
        "torch_threads": torch.get_num_threads() if hasattr(torch, "get_num_threads") else None,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "crowdfm_commit": _commit(),
        "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
